"""The MAVLink offboard service: commander (pure logic), MAVLink edge and asyncio daemon."""
