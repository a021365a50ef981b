"""Helpers shared by several test modules. A test module imports from here (or takes a
fixture from a conftest.py), never from another test module."""
