"""MAVLink on the wire: the compiled codecs of the hot messages, framing of a byte stream, the
parameter-value encoding and the event loop both processes run. Depends on :mod:`flightctl.core` only."""
