"""MAVLink FTP answered as a server with no files (pure), so ground stations fall back to the
parameter protocol at once instead of waiting out their FTP retries."""

from __future__ import annotations

import pytest

from flightctl.service import ftp


def request(seq: int, opcode: int, path: bytes = b"", session: int = 0, offset: int = 0) -> bytes:
    return (ftp.HEADER.pack(seq, session, opcode, len(path), 0, 0, 0, offset) + path).ljust(ftp.PAYLOAD_LEN, b"\x00")


def parse(payload: bytes):
    seq, session, opcode, size, req_opcode, _burst, _pad, offset = ftp.HEADER.unpack_from(payload)
    return seq, session, opcode, req_opcode, offset, payload[ftp.HEADER.size:ftp.HEADER.size + size]


def test_opening_the_parameter_file_is_nak_file_not_found():
    # what MAVProxy asks for first; a NAK with req_opcode OpenFileRO makes it fall back
    answer = ftp.reply(request(41, ftp.OPEN_FILE_RO, b"@PARAM/param.pck?withdefaults=1", session=3))
    assert len(answer) == ftp.PAYLOAD_LEN
    assert parse(answer) == (42, 3, ftp.NAK, ftp.OPEN_FILE_RO, 0, bytes((ftp.ERR_FILE_NOT_FOUND,)))


@pytest.mark.parametrize(("opcode", "path", "error"), [
    (ftp.LIST_DIRECTORY, b"/", ftp.ERR_EOF),  # the root exists and is empty
    (ftp.LIST_DIRECTORY_WITH_TIME, b"", ftp.ERR_EOF),
    (ftp.LIST_DIRECTORY, b"/fs/microsd", ftp.ERR_FILE_NOT_FOUND),
    (ftp.OPEN_FILE_WO, b"/x", ftp.ERR_FILE_NOT_FOUND),
    (ftp.CALC_FILE_CRC32, b"/x", ftp.ERR_FILE_NOT_FOUND),
    (ftp.READ_FILE, b"", ftp.ERR_INVALID_SESSION),
    (ftp.BURST_READ_FILE, b"", ftp.ERR_INVALID_SESSION),
    (ftp.WRITE_FILE, b"abc", ftp.ERR_INVALID_SESSION),
    (ftp.CREATE_FILE, b"/x", ftp.ERR_FILE_PROTECTED),
    (ftp.CREATE_DIRECTORY, b"/d", ftp.ERR_FILE_PROTECTED),
    (0, b"", ftp.ERR_UNKNOWN_COMMAND),
    (99, b"", ftp.ERR_UNKNOWN_COMMAND),
])
def test_every_other_request_gets_the_nak_an_empty_read_only_server_gives(opcode, path, error):
    seq, _session, op, req, _offset, data = parse(ftp.reply(request(65535, opcode, path)))
    assert (seq, op, req, data) == (0, ftp.NAK, opcode, bytes((error,)))  # seq wraps at 16 bits


@pytest.mark.parametrize("opcode", [ftp.TERMINATE_SESSION, ftp.RESET_SESSIONS])
def test_session_resets_are_acknowledged(opcode):
    assert parse(ftp.reply(request(7, opcode, session=2, offset=5))) == (8, 2, ftp.ACK, opcode, 5, b"")


def test_replies_and_short_payloads_are_not_answered():
    assert ftp.reply(request(1, ftp.ACK)) is None  # another server's reply: no ping-pong
    assert ftp.reply(request(1, ftp.NAK)) is None
    assert ftp.reply(b"\x01\x02") is None
