"""STATUSTEXT longer than one message: MAVLink 2 chunks (id, chunk_seq), sent by the daemon and
joined by the bundled client. No sockets: the daemon's links and the client's parser directly."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightctl.client import Client
from flightctl.params import load_setup
from flightctl.service.daemon import Daemon, ServeOptions


class FakeLink:
    name = "gcs"

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent: list = []

    def send(self, msg) -> None:
        self.sent.append(msg)


@pytest.fixture(scope="module")
def daemon():
    d = Daemon(load_setup(), ServeOptions(log_dir=None))
    return d


def said(daemon, text: str) -> list:
    link = FakeLink()
    daemon.links[:] = [link]
    daemon.telemetry.statustext(4, text)
    return link.sent


@pytest.mark.parametrize("length,chunks", [(10, 1), (50, 1), (51, 2), (100, 3), (120, 3), (400, 4)])
def test_long_texts_go_out_in_50_byte_chunks_with_one_id(daemon, length, chunks):
    text = "".join(chr(ord("a") + i % 26) for i in range(length))
    sent = said(daemon, text)
    assert len(sent) == chunks
    ids = {m.id for m in sent}
    assert len(ids) == 1 and (ids == {0}) == (chunks == 1)  # id 0 only for a single chunk
    assert [m.chunk_seq for m in sent] == list(range(chunks))
    if chunks > 1:
        assert all(len(m.text) == 50 for m in sent[:-1]) and len(sent[-1].text) < 50  # the last is not full
    assert "".join(m.text for m in sent) == text[:199]  # at most 4 chunks, the last never full


def test_the_client_joins_the_chunks_and_keeps_single_texts(daemon):
    long_text = "arming refused: attitude rate 500 Hz does not divide the 250 Hz sensor rate"
    client = Client.__new__(Client)  # no socket: only its parser
    client.mav = mavlink.MAVLink(None)
    client.last, client.sim_ms, client.statustexts, client.acks, client._chunks = {}, 0, [], [], {}
    frames = b"".join(m.pack(FakeLink().mav) for m in said(daemon, long_text) + said(daemon, "armed"))
    client._parse(frames)
    assert client.statustexts == [long_text, "armed"]
    assert len(said(daemon, "x" * 60)) == 2 and said(daemon, "y" * 60)[0].id != said(daemon, "z" * 60)[0].id
