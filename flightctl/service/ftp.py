"""MAVLink FTP (FILE_TRANSFER_PROTOCOL, id 110) answered as a server with no files.

Ground stations try MAVLink FTP before the parameter protocol: MAVProxy asks for
``@PARAM/param.pck`` and, unanswered, waits out about 11 s of retries before it falls back
to PARAM_REQUEST_LIST. flightctl serves its parameters only through the parameter protocol,
so it answers every FTP request at once the way an FTP server with an empty, read-only
file system would: opening or listing a path is NAKed (file not found / end of directory),
reads and writes name no open session, session resets are acknowledged. MAVProxy then
falls back immediately.

Payload layout and codes: https://mavlink.io/en/services/ftp.html (header
``seq u16, session u8, opcode u8, size u8, req_opcode u8, burst_complete u8, padding u8,
offset u32``, then up to 239 data bytes; the reply's seq is the request's plus one).
Pure: bytes in, bytes out.
"""

from __future__ import annotations

import struct

HEADER = struct.Struct("<HBBBBBBI")
PAYLOAD_LEN = 251  # FILE_TRANSFER_PROTOCOL.payload

# opcodes
TERMINATE_SESSION, RESET_SESSIONS, LIST_DIRECTORY, OPEN_FILE_RO, READ_FILE = 1, 2, 3, 4, 5
CREATE_FILE, WRITE_FILE, REMOVE_FILE, CREATE_DIRECTORY, REMOVE_DIRECTORY = 6, 7, 8, 9, 10
OPEN_FILE_WO, TRUNCATE_FILE, RENAME, CALC_FILE_CRC32, BURST_READ_FILE = 11, 12, 13, 14, 15
LIST_DIRECTORY_WITH_TIME = 16
ACK, NAK = 128, 129

# NAK error codes (first data byte)
ERR_INVALID_SESSION, ERR_EOF, ERR_UNKNOWN_COMMAND, ERR_FILE_PROTECTED, ERR_FILE_NOT_FOUND = 4, 6, 7, 9, 10

_NOT_FOUND = frozenset({OPEN_FILE_RO, OPEN_FILE_WO, REMOVE_FILE, REMOVE_DIRECTORY, TRUNCATE_FILE, RENAME,
                        CALC_FILE_CRC32})
_NO_SESSION = frozenset({READ_FILE, BURST_READ_FILE, WRITE_FILE})
_READ_ONLY = frozenset({CREATE_FILE, CREATE_DIRECTORY})
_LISTING = frozenset({LIST_DIRECTORY, LIST_DIRECTORY_WITH_TIME})


def reply(request: bytes) -> bytes | None:
    """The reply payload (251 bytes) to one request payload; None if it is not a request."""
    if len(request) < HEADER.size:
        return None
    seq, session, opcode, size, _req, _burst, _pad, offset = HEADER.unpack_from(request)
    if opcode >= ACK:  # a reply from another server, not a request
        return None
    if opcode in (TERMINATE_SESSION, RESET_SESSIONS):
        return _pack(seq, session, ACK, opcode, offset, b"")
    if opcode in _LISTING:
        path = request[HEADER.size:HEADER.size + size].split(b"\x00", 1)[0].strip(b"/")
        error = ERR_EOF if path == b"" else ERR_FILE_NOT_FOUND  # "/" exists and is empty
    elif opcode in _NOT_FOUND:
        error = ERR_FILE_NOT_FOUND
    elif opcode in _NO_SESSION:
        error = ERR_INVALID_SESSION
    elif opcode in _READ_ONLY:
        error = ERR_FILE_PROTECTED
    else:
        error = ERR_UNKNOWN_COMMAND
    return _pack(seq, session, NAK, opcode, offset, bytes((error,)))


def _pack(seq: int, session: int, opcode: int, req_opcode: int, offset: int, data: bytes) -> bytes:
    head = HEADER.pack((seq + 1) & 0xFFFF, session, opcode, len(data), req_opcode, 0, 0, offset)
    return (head + data).ljust(PAYLOAD_LEN, b"\x00")
