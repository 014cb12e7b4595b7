"""The PIL wire protocol between the simulation node (host) and the edge node (the Pi).

Imports only numpy and the standard library: this module is installed alone into the arm64 image,
and it is the one thing the two nodes share. Nothing on the wire is executed or unpickled; arrays
are built with ``np.frombuffer`` over lengths that were checked first.

Frame
-----
Every message is one frame: a 16-byte header, then ``payload_length`` bytes of payload. All
integers and floats are little-endian (``struct`` format ``<4sBBHII`` for the header)::

    offset size type    field
    0      4    bytes   magic           b"EDGD"
    4      1    uint8   version         1
    5      1    uint8   message type    1 OBSERVATION, 2 ACTION, 3 ERROR, 4 HELLO, 5 READY
    6      2    uint16  flags           per type; bits not defined for the type must be 0; bit 15
                                        (``FLAG_MAC``, any type) marks a sealed frame: its payload
                                        ends with a 32-byte HMAC tag (``edge.auth``), which the
                                        receiver checks and strips before decoding
    8      4    uint32  sequence number the client's step counter; a reply echoes it
    12     4    uint32  payload length  bytes after the header (at most ``max_payload``)

For example an OBSERVATION with sequence number 0x01020304 and a 56-byte payload has the header
``45 44 47 44 01 01 00 00 04 03 02 01 38 00 00 00``.

Array block (OBSERVATION payload)
---------------------------------
An ordered list of arrays, each described before its data. Every descriptor and every data
section starts at a multiple of 4 bytes from the payload's start, so float32 views are aligned::

    offset size        type    field
    0      1           uint8   array count
    1      3           -       reserved, 0
    then, per array:
    +0     1           uint8   dtype code      1 uint8, 2 float32 (little-endian)
    +1     1           uint8   ndim            0..8
    +2     2           -       reserved, 0
    +4     4*ndim      uint32  dims            C order, outermost first
    +4+4n  nbytes      -       data            prod(dims) * itemsize bytes, C order
    ...    0..3        -       padding, 0      up to the next multiple of 4

The block must end exactly at the payload's end. An OBSERVATION carries two arrays, in this
order: ``pixels`` (uint8, H x W x 3) and ``nav`` (float32, length N); the decoder is told the
H x W x 3 and N it expects. No OBSERVATION flags are defined.

ACTION payload (flag bit 0, ``FLAG_HAS_MEAN``: the mean is present)::

    0      8           float32 x 2  action         (longitudinal, lateral), finite
    8      8           float64      compute_s      edge compute time in SECONDS, finite, >= 0:
                                                   from the observation fully received to the
                                                   action ready to send (time.perf_counter)
    16     8           float32 x 2  mean           only with FLAG_HAS_MEAN, finite

so the payload is exactly 16 bytes, or 24 with the mean.

ERROR payload: ``uint16`` error code (an :class:`ErrorCode`, or an application code >= 100),
then the message as UTF-8 (the rest of the payload; the encoder truncates it to
``MAX_ERROR_MESSAGE_BYTES``).

HELLO / READY payload: free UTF-8 text (e.g. the client's settings, the edge's model names),
possibly empty; the protocol does not interpret it. Whoever reads a peer's text as JSON (the handshake
of ``edge.auth``, the PIL client's READY info) parses it with :func:`decode_json` only: at most
``MAX_JSON_BYTES`` bytes nested at most ``MAX_JSON_DEPTH`` deep, checked by a scan of the brackets
before ``json.loads`` runs, so deep nesting is a :class:`BadJson` error, never a ``RecursionError``.

Returned arrays
---------------
``decode_observation`` returns READ-ONLY VIEWS into the frame's buffer (no copy of the image);
call ``.copy()`` before mutating, and do not mutate the buffer you passed while the views live
(``read_frame`` returns immutable ``bytes``, so its frames are safe). ``decode_action`` returns
new, writable float32 arrays (two floats each).

Errors
------
Every check raises a subclass of :class:`ProtocolError` with an :class:`ErrorCode` (``.code``), a
message naming the field and the values seen, and ``.seq`` once magic and version were valid. The edge
server answers ``encode_error(e.seq or 0, e.code, str(e))``. Errors with ``fatal = True`` (bad
magic, unsupported version, oversize payload) mean the byte stream can no longer be trusted:
reply if possible, then close the connection; after any other error the stream is intact and the
next frame can be read. Encoders raise ``ValueError`` for arguments they cannot put on the wire;
they do not check values (NaN, inf): the receiver does, so a fault injector can send them.
"""

from __future__ import annotations

import contextlib
import enum
import itertools
import json
import re
import struct
import time
from collections.abc import Iterator
from typing import Any, ClassVar, NamedTuple

import numpy as np

MAGIC = b"EDGD"
VERSION = 1
HEADER = struct.Struct("<4sBBHII")
HEADER_SIZE = HEADER.size  # 16
DEFAULT_MAX_PAYLOAD = 4 * 1024 * 1024  # an 80x160x3 observation is ~38 KB
MAX_NDIM = 8
MAX_ERROR_MESSAGE_BYTES = 1024
MAX_JSON_BYTES = 64 * 1024  # a peer's JSON text (decode_json); the edge's READY info is ~400 bytes
MAX_JSON_DEPTH = 16  # nesting levels of arrays and objects (the READY info has 2)
ACTION_DIM = 2
FLAG_HAS_MEAN = 0x0001
FLAG_MAC = 0x8000  # any type: the frame is sealed (edge.auth): a 32-byte HMAC tag ends the payload
_UINT32_MAX = 0xFFFFFFFF


class MessageType(enum.IntEnum):
    """The header's message-type byte."""

    OBSERVATION = 1
    ACTION = 2
    ERROR = 3
    HELLO = 4
    READY = 5


_ALLOWED_FLAGS = {
    MessageType.OBSERVATION: 0,
    MessageType.ACTION: FLAG_HAS_MEAN,
    MessageType.ERROR: 0,
    MessageType.HELLO: 0,
    MessageType.READY: 0,
}


class ErrorCode(enum.IntEnum):
    """Codes carried by ERROR frames: protocol violations below 100, application failures from 100."""

    BAD_MAGIC = 1
    UNSUPPORTED_VERSION = 2
    PAYLOAD_TOO_LARGE = 3
    UNKNOWN_MESSAGE_TYPE = 4
    UNEXPECTED_MESSAGE_TYPE = 5
    BAD_FLAGS = 6
    LENGTH_MISMATCH = 7
    BAD_ARRAY_DESCRIPTOR = 8
    SHAPE_MISMATCH = 9
    DTYPE_MISMATCH = 10
    NON_FINITE = 11
    OUT_OF_RANGE = 12
    BAD_TEXT = 13
    AUTH_FAILED = 14  # handshake refused, frame not sealed, bad MAC, replayed or reordered seq (fatal)
    INTERNAL = 100  # the edge could not compute an action (model failure, not a bad frame)
    BUSY = 101  # the edge is serving another client; try again later (the connection is closed)


def _as_code(code: int) -> ErrorCode | int:
    try:
        return ErrorCode(code)
    except ValueError:
        return int(code)


# ---------------------------------------------------------------------------------------------
# Errors


class ProtocolError(Exception):
    """A frame that breaks the protocol; ``code`` goes into the ERROR reply."""

    fatal: ClassVar[bool] = False

    def __init__(self, code: int, message: str, *, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = _as_code(code)
        self.message = message
        self.seq = seq

    def __repr__(self) -> str:
        return f"{type(self).__name__}(code={int(self.code)}, message={self.message!r}, seq={self.seq})"


class _CodedError(ProtocolError):
    CODE: ClassVar[ErrorCode]

    def __init__(self, message: str, *, seq: int | None = None) -> None:
        super().__init__(self.CODE, message, seq=seq)


class BadMagic(_CodedError):
    """The first 4 bytes are not ``MAGIC``: not our protocol, or the stream lost its framing."""

    CODE = ErrorCode.BAD_MAGIC
    fatal = True


class UnsupportedVersion(_CodedError):
    """A protocol version this module does not speak."""

    CODE = ErrorCode.UNSUPPORTED_VERSION
    fatal = True


class PayloadTooLarge(_CodedError):
    """The header declares more payload than the receiver accepts (refused before reading it)."""

    CODE = ErrorCode.PAYLOAD_TOO_LARGE
    fatal = True


class UnknownMessageType(_CodedError):
    """A message-type byte that is not a :class:`MessageType`."""

    CODE = ErrorCode.UNKNOWN_MESSAGE_TYPE


class UnexpectedMessageType(_CodedError):
    """A valid message type, but not the one this decoder reads."""

    CODE = ErrorCode.UNEXPECTED_MESSAGE_TYPE


class BadFlags(_CodedError):
    """Flag bits that are not defined for the message type."""

    CODE = ErrorCode.BAD_FLAGS


class LengthMismatch(_CodedError):
    """The bytes present do not match the declared payload length or the payload's fixed layout."""

    CODE = ErrorCode.LENGTH_MISMATCH


class BadArrayDescriptor(_CodedError):
    """An array descriptor that is malformed or inconsistent with the bytes that follow it."""

    CODE = ErrorCode.BAD_ARRAY_DESCRIPTOR


class ShapeMismatch(_CodedError):
    """Well-formed arrays, but not the count or shapes the receiver expects."""

    CODE = ErrorCode.SHAPE_MISMATCH


class DtypeMismatch(_CodedError):
    """A well-formed array of the wrong dtype."""

    CODE = ErrorCode.DTYPE_MISMATCH


class NonFiniteValue(_CodedError):
    """NaN or infinity where a finite number is required."""

    CODE = ErrorCode.NON_FINITE


class ValueOutOfRange(_CodedError):
    """A finite value outside its domain (e.g. a negative compute time)."""

    CODE = ErrorCode.OUT_OF_RANGE


class BadText(_CodedError):
    """Text that is not valid UTF-8."""

    CODE = ErrorCode.BAD_TEXT


class BadJson(BadText):
    """Text that is not the bounded JSON its reader expects (:func:`decode_json`): not JSON, over
    ``MAX_JSON_BYTES`` or nested deeper than ``MAX_JSON_DEPTH``."""


class AuthFailed(_CodedError):
    """An authentication failure (edge.auth): the peer cannot be trusted, so the connection ends."""

    CODE = ErrorCode.AUTH_FAILED
    fatal = True


class FrameDeadline(TimeoutError):
    """A frame did not arrive whole before its deadline (``read_frame(deadline=...)``); the stream is
    no longer usable."""


class ConnectionClosed(ConnectionError):
    """The peer closed the connection in the middle of a frame (``read_frame`` returns None when it
    closes cleanly between frames)."""


# ---------------------------------------------------------------------------------------------
# Header and frames


class Header(NamedTuple):
    """A validated header (magic and version are implied)."""

    msg_type: MessageType
    flags: int
    seq: int
    payload_length: int


class Frame(NamedTuple):
    """A frame as ``read_frame`` returns it: the header and exactly ``payload_length`` bytes."""

    header: Header
    payload: bytes


FrameLike = bytes | bytearray | memoryview | Frame  # what decoders accept: a whole frame, or read_frame's


def _check_u32(name: str, value: int) -> int:
    value = int(value)
    if not 0 <= value <= _UINT32_MAX:
        raise ValueError(f"{name} must fit in uint32 (0..{_UINT32_MAX}), got {value}")
    return value


def encode_header(msg_type: int, seq: int, payload_length: int, flags: int = 0) -> bytes:
    """The 16 header bytes for a frame."""
    if not 0 <= int(msg_type) <= 0xFF:
        raise ValueError(f"message type must fit in uint8, got {msg_type}")
    if not 0 <= int(flags) <= 0xFFFF:
        raise ValueError(f"flags must fit in uint16, got {flags}")
    return HEADER.pack(MAGIC, VERSION, int(msg_type), int(flags), _check_u32("seq", seq),
                       _check_u32("payload length", payload_length))


def encode_frame(msg_type: int, seq: int, payload: bytes = b"", flags: int = 0,
                 max_payload: int = DEFAULT_MAX_PAYLOAD) -> bytes:
    """Header + payload; refuses payloads the default receiver would refuse."""
    if len(payload) > max_payload:
        raise ValueError(f"payload of {len(payload)} bytes exceeds max_payload {max_payload}")
    return encode_header(msg_type, seq, len(payload), flags) + bytes(payload)


def _parse_framing(data: Any, max_payload: int) -> tuple[int, int, int, int]:
    """Check what framing depends on (magic, version, length limit); return raw (type, flags, seq, length)."""
    magic, version, msg_type, flags, seq, length = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise BadMagic(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise UnsupportedVersion(f"protocol version {version} is not supported (this side speaks {VERSION})")
    if length > max_payload:
        raise PayloadTooLarge(f"declared payload of {length} bytes exceeds max_payload {max_payload}", seq=seq)
    return msg_type, flags, seq, length


def _known_type(msg_type: int, seq: int) -> MessageType:
    try:
        return MessageType(msg_type)
    except ValueError:
        known = ", ".join(f"{t.value} {t.name}" for t in MessageType)
        raise UnknownMessageType(f"unknown message type {msg_type} (known: {known})", seq=seq) from None


def decode_header(data: bytes | bytearray | memoryview, max_payload: int = DEFAULT_MAX_PAYLOAD) -> Header:
    """Validate and parse the first ``HEADER_SIZE`` bytes of ``data``."""
    if len(data) < HEADER_SIZE:
        raise LengthMismatch(f"frame has {len(data)} bytes, shorter than the {HEADER_SIZE}-byte header")
    msg_type, flags, seq, length = _parse_framing(data, max_payload)
    return Header(_known_type(msg_type, seq), flags, seq, length)


def _split(frame: FrameLike, max_payload: int) -> tuple[Header, memoryview]:
    """A validated header and the payload of a whole frame (bytes) or of a ``Frame``."""
    if isinstance(frame, Frame):
        header, payload = frame.header, memoryview(frame.payload)
        if header.payload_length > max_payload:
            raise PayloadTooLarge(f"declared payload of {header.payload_length} bytes exceeds max_payload "
                                  f"{max_payload}", seq=header.seq)
        header = header._replace(msg_type=_known_type(header.msg_type, header.seq))
    else:
        view = memoryview(frame).cast("B")
        header = decode_header(view, max_payload)
        payload = view[HEADER_SIZE:]
    if len(payload) != header.payload_length:
        shortfall = "short" if len(payload) < header.payload_length else "long"
        raise LengthMismatch(f"payload is {len(payload)} bytes but the header declares {header.payload_length} "
                             f"(frame too {shortfall})", seq=header.seq)
    return header, payload


def _expect(header: Header, msg_type: MessageType) -> None:
    if header.msg_type != msg_type:
        raise UnexpectedMessageType(f"expected {msg_type.name}, got {MessageType(header.msg_type).name}",
                                    seq=header.seq)
    undefined = header.flags & ~_ALLOWED_FLAGS[msg_type]
    if undefined:
        raise BadFlags(f"flags 0x{header.flags:04x} set bits 0x{undefined:04x} not defined for {msg_type.name}",
                       seq=header.seq)


@contextlib.contextmanager
def _stamped(seq: int) -> Iterator[None]:
    """Stamp the frame's sequence number on any ProtocolError raised while decoding its payload."""
    try:
        yield
    except ProtocolError as exc:
        if exc.seq is None:
            exc.seq = seq
        raise


# ---------------------------------------------------------------------------------------------
# Array block

_DTYPES = {1: np.dtype("u1"), 2: np.dtype("<f4")}
_DTYPE_CODES = {np.dtype("u1"): 1, np.dtype("<f4"): 2}
_MAX_SHAPE_BYTES = int(np.iinfo(np.intp).max)  # numpy refuses a shape whose nonzero dims exceed it
_PREAMBLE = struct.Struct("<B3x")
_DESCRIPTOR = struct.Struct("<BBH")


def _pad(n: int) -> int:
    return -n % 4


def encode_arrays(arrays: list[np.ndarray] | tuple[np.ndarray, ...]) -> bytes:
    """An array block: uint8 or float32 arrays, in order, each with its descriptor."""
    if len(arrays) > 0xFF:
        raise ValueError(f"at most 255 arrays per block, got {len(arrays)}")
    parts = [_PREAMBLE.pack(len(arrays))]
    for i, array in enumerate(arrays):
        array = np.asarray(array)
        wire = array.dtype.newbyteorder("<") if array.dtype.byteorder != "|" else array.dtype
        if wire not in _DTYPE_CODES:
            raise ValueError(f"array {i} has dtype {array.dtype}; the wire carries uint8 and float32 only")
        if array.ndim > MAX_NDIM:
            raise ValueError(f"array {i} has {array.ndim} dims, at most {MAX_NDIM}")
        data = array.astype(wire, copy=False).tobytes(order="C")
        parts.append(_DESCRIPTOR.pack(_DTYPE_CODES[wire], array.ndim, 0))
        parts.append(struct.pack(f"<{array.ndim}I", *(_check_u32(f"array {i} dim", d) for d in array.shape)))
        parts.append(data)
        parts.append(b"\x00" * _pad(len(data)))
    return b"".join(parts)


def decode_arrays(payload: bytes | bytearray | memoryview) -> list[np.ndarray]:
    """The arrays of an array block, as read-only views into ``payload``; every declared size is
    checked against the bytes present before any array is built."""
    view = memoryview(payload).cast("B")
    total = len(view)
    if total < _PREAMBLE.size:
        raise BadArrayDescriptor(f"array block of {total} bytes is shorter than its {_PREAMBLE.size}-byte preamble")
    if any(view[1:4]):
        raise BadArrayDescriptor(f"array block preamble reserved bytes are {bytes(view[1:4]).hex()}, expected 000000")
    (count,) = _PREAMBLE.unpack_from(view, 0)
    offset = _PREAMBLE.size
    arrays = []
    for i in range(count):
        if total - offset < _DESCRIPTOR.size:
            raise BadArrayDescriptor(f"array {i} of {count}: descriptor needs {_DESCRIPTOR.size} bytes at offset "
                                     f"{offset}, {total - offset} left")
        code, ndim, reserved = _DESCRIPTOR.unpack_from(view, offset)
        if code not in _DTYPES:
            raise BadArrayDescriptor(f"array {i}: unknown dtype code {code} (1 uint8, 2 float32)")
        if ndim > MAX_NDIM:
            raise BadArrayDescriptor(f"array {i}: ndim {ndim} exceeds {MAX_NDIM}")
        if reserved:
            raise BadArrayDescriptor(f"array {i}: reserved descriptor field is {reserved}, expected 0")
        offset += _DESCRIPTOR.size
        if total - offset < 4 * ndim:
            raise BadArrayDescriptor(f"array {i}: {ndim} dims need {4 * ndim} bytes, {total - offset} left")
        dims = struct.unpack_from(f"<{ndim}I", view, offset)
        offset += 4 * ndim
        dtype = _DTYPES[code]
        count_items = 1
        for d in dims:
            count_items *= d
        nonzero = 1
        for d in dims:
            nonzero *= max(d, 1)
        if count_items == 0 and nonzero * dtype.itemsize > _MAX_SHAPE_BYTES:  # e.g. (0, 2**32-1, 2**32-1):
            raise BadArrayDescriptor(f"array {i}: dims {tuple(dims)} describe more than an array can address "
                                     "(empty, but no array of that shape can be built)")
        nbytes = count_items * dtype.itemsize
        padding = _pad(nbytes)
        if total - offset < nbytes + padding:
            raise BadArrayDescriptor(f"array {i}: {dtype.name} {tuple(dims)} declares {nbytes} data bytes "
                                     f"(+{padding} padding) but only {total - offset} remain in the payload")
        if any(view[offset + nbytes:offset + nbytes + padding]):
            raise BadArrayDescriptor(f"array {i}: padding after the data is not zero")
        try:
            array = np.frombuffer(view, dtype=dtype, count=count_items, offset=offset).reshape(dims)
        except ValueError as exc:  # a guard: whatever numpy cannot build is a bad descriptor, not a crash
            raise BadArrayDescriptor(f"array {i}: {dtype.name} {tuple(dims)} cannot be built: {exc}") from None
        array.flags.writeable = False  # also when the caller's buffer is mutable
        arrays.append(array)
        offset += nbytes + padding
    if offset != total:
        raise LengthMismatch(f"{total - offset} unexpected bytes after the last of {count} arrays")
    return arrays


# ---------------------------------------------------------------------------------------------
# Messages


def encode_observation(seq: int, pixels: np.ndarray, nav: np.ndarray) -> bytes:
    """An OBSERVATION frame: ``pixels`` uint8 H x W x 3 and ``nav`` as float32 (1-D)."""
    pixels = np.asarray(pixels)
    if pixels.dtype != np.uint8 or pixels.ndim != 3:
        raise ValueError(f"pixels must be uint8 H x W x C, got {pixels.dtype} {pixels.shape}")
    nav = np.asarray(nav, dtype=np.float32)
    if nav.ndim != 1:
        raise ValueError(f"nav must be 1-D, got shape {nav.shape}")
    return encode_frame(MessageType.OBSERVATION, seq, encode_arrays((pixels, nav)))


def decode_observation(
    frame: FrameLike,
    *,
    pixels_shape: tuple[int, ...],
    nav_len: int,
    max_payload: int = DEFAULT_MAX_PAYLOAD,
) -> tuple[int, np.ndarray, np.ndarray]:
    """(seq, pixels, nav) of an OBSERVATION, checked against the expected shapes and for finite nav;
    the arrays are read-only views into the frame."""
    header, payload = _split(frame, max_payload)
    with _stamped(header.seq):
        _expect(header, MessageType.OBSERVATION)
        arrays = decode_arrays(payload)
        if len(arrays) != 2:
            raise ShapeMismatch(f"observation carries {len(arrays)} arrays, expected 2 (pixels, nav)")
        pixels, nav = arrays
        if pixels.dtype != np.uint8:
            raise DtypeMismatch(f"pixels are {pixels.dtype}, expected uint8")
        if pixels.shape != tuple(pixels_shape):
            raise ShapeMismatch(f"pixels have shape {pixels.shape}, expected {tuple(pixels_shape)}")
        if nav.dtype != np.float32:
            raise DtypeMismatch(f"nav is {nav.dtype}, expected float32")
        if nav.shape != (nav_len,):
            raise ShapeMismatch(f"nav has shape {nav.shape}, expected ({nav_len},)")
        _check_finite("nav", nav)
    return header.seq, pixels, nav


def _check_finite(name: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        where = ", ".join(f"{name}[{i}]={values[i]}" for i in np.flatnonzero(bad)[:5])
        raise NonFiniteValue(f"{name} must be finite: {where}")


_F2 = struct.Struct("<2f")
_F64 = struct.Struct("<d")


def _pair(name: str, values: Any) -> np.ndarray:
    array = np.asarray(values, dtype=np.float32)
    if array.shape != (ACTION_DIM,):
        raise ValueError(f"{name} must have shape ({ACTION_DIM},), got {array.shape}")
    return array


def encode_action(seq: int, action: np.ndarray, compute_s: float, mean: np.ndarray | None = None) -> bytes:
    """An ACTION frame: the action, the edge's compute time in seconds and, optionally, the mean."""
    parts = [_F2.pack(*_pair("action", action)), _F64.pack(float(compute_s))]
    flags = 0
    if mean is not None:
        parts.append(_F2.pack(*_pair("mean", mean)))
        flags |= FLAG_HAS_MEAN
    return encode_frame(MessageType.ACTION, seq, b"".join(parts), flags)


def decode_action(
    frame: FrameLike, *, max_payload: int = DEFAULT_MAX_PAYLOAD
) -> tuple[int, np.ndarray, float, np.ndarray | None]:
    """(seq, action, compute_s, mean or None) of an ACTION; the arrays are new float32 arrays."""
    header, payload = _split(frame, max_payload)
    with _stamped(header.seq):
        _expect(header, MessageType.ACTION)
        has_mean = bool(header.flags & FLAG_HAS_MEAN)
        expected = 24 if has_mean else 16
        if len(payload) != expected:
            raise LengthMismatch(f"ACTION payload is {len(payload)} bytes, expected {expected} "
                                 f"({'with' if has_mean else 'without'} mean)")
        action = np.array(_F2.unpack_from(payload, 0), dtype=np.float32)
        (compute_s,) = _F64.unpack_from(payload, 8)
        mean = np.array(_F2.unpack_from(payload, 16), dtype=np.float32) if has_mean else None
        _check_finite("action", action)
        if not np.isfinite(compute_s):
            raise NonFiniteValue(f"compute_s must be finite, got {compute_s}")
        if compute_s < 0:
            raise ValueOutOfRange(f"compute_s must be >= 0, got {compute_s}")
        if mean is not None:
            _check_finite("mean", mean)
    return header.seq, action, compute_s, mean


def _truncate_utf8(text: str, limit: int) -> bytes:
    data = text.encode("utf-8")
    if len(data) <= limit:
        return data
    return data[:limit].decode("utf-8", errors="ignore").encode("utf-8")  # cut at a character boundary


def encode_error(seq: int, code: int, message: str) -> bytes:
    """An ERROR frame; the message is cut to ``MAX_ERROR_MESSAGE_BYTES`` so reporting cannot fail."""
    if not 0 <= int(code) <= 0xFFFF:
        raise ValueError(f"error code must fit in uint16, got {code}")
    payload = struct.pack("<H", int(code)) + _truncate_utf8(str(message), MAX_ERROR_MESSAGE_BYTES)
    return encode_frame(MessageType.ERROR, seq, payload)


def decode_error(
    frame: FrameLike, *, max_payload: int = DEFAULT_MAX_PAYLOAD
) -> tuple[int, int, str]:
    """(seq, code, message) of an ERROR. Codes outside :class:`ErrorCode` are returned as ints, and
    invalid UTF-8 is replaced rather than refused, so a report is never lost to a second error."""
    header, payload = _split(frame, max_payload)
    with _stamped(header.seq):
        _expect(header, MessageType.ERROR)
        if len(payload) < 2:
            raise LengthMismatch(f"ERROR payload is {len(payload)} bytes, needs at least 2 for the code")
        (code,) = struct.unpack_from("<H", payload, 0)
        message = bytes(payload[2:]).decode("utf-8", errors="replace")
    return header.seq, _as_code(code), message


def _encode_text(msg_type: MessageType, seq: int, text: str) -> bytes:
    return encode_frame(msg_type, seq, text.encode("utf-8"))


def _decode_text(frame: FrameLike, msg_type: MessageType, max_payload: int) -> tuple[int, str]:
    header, payload = _split(frame, max_payload)
    with _stamped(header.seq):
        _expect(header, msg_type)
        try:
            text = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise BadText(f"{msg_type.name} text is not UTF-8: {exc.reason} at byte {exc.start}") from None
    return header.seq, text


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_JSON_BRACKETS = re.compile(r"[\[\]{}]")
_DEPTH_STEP = {"[": 1, "{": 1, "]": -1, "}": -1}


def json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in ``text``: its brackets counted outside strings. For
    text ``json.loads`` accepts this is exact; for other text it is never below the depth ``json.loads``
    reaches before it fails (both read the strings alike up to its first error)."""
    brackets = _JSON_BRACKETS.findall(_JSON_STRING.sub("", text))
    return max(itertools.accumulate(_DEPTH_STEP[b] for b in brackets), default=0)


def decode_json(text: str | bytes, what: str = "JSON text", *, max_bytes: int = MAX_JSON_BYTES,
                max_depth: int = MAX_JSON_DEPTH) -> Any:
    """A peer's JSON ``text``, bounded: at most ``max_bytes`` (UTF-8) and ``max_depth`` levels of nesting,
    both checked before ``json.loads`` runs. Raises :class:`BadJson` naming ``what`` and the reason (never
    a ``RecursionError`` or ``UnicodeDecodeError``)."""
    data = bytes(text) if isinstance(text, (bytes, bytearray, memoryview)) else None
    size = len(data) if data is not None else len(text.encode("utf-8", errors="surrogatepass"))
    if size > max_bytes:
        raise BadJson(f"{what} is {size} bytes, over the {max_bytes}-byte cap for JSON")
    if data is not None:
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise BadJson(f"{what} is not UTF-8: {exc.reason} at byte {exc.start}") from None
    depth = json_depth(text)
    if depth > max_depth:
        raise BadJson(f"{what} is nested {depth} deep, deeper than the {max_depth} levels accepted")
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:  # RecursionError: a guard only, the depth was checked
        raise BadJson(f"{what} is not JSON: {exc}") from None


def encode_hello(seq: int, info: str = "") -> bytes:
    """A HELLO frame (client to edge) with free text, e.g. the client's settings."""
    return _encode_text(MessageType.HELLO, seq, info)


def decode_hello(frame: FrameLike, *, max_payload: int = DEFAULT_MAX_PAYLOAD) -> tuple[int, str]:
    """(seq, info) of a HELLO."""
    return _decode_text(frame, MessageType.HELLO, max_payload)


def encode_ready(seq: int, info: str = "") -> bytes:
    """A READY frame (edge to client, once its models are loaded) with free text, e.g. model names."""
    return _encode_text(MessageType.READY, seq, info)


def decode_ready(frame: FrameLike, *, max_payload: int = DEFAULT_MAX_PAYLOAD) -> tuple[int, str]:
    """(seq, info) of a READY."""
    return _decode_text(frame, MessageType.READY, max_payload)


# ---------------------------------------------------------------------------------------------
# Stream I/O (blocking sockets or binary files)


def _read_exactly(source: Any, n: int, what: str, *, eof_ok: bool, deadline: float | None = None) -> bytes | None:
    """Exactly ``n`` bytes; None on EOF before the first byte if ``eof_ok``, else ConnectionClosed; a
    socket source gets at most until ``deadline`` (time.monotonic) for all of them, else FrameDeadline."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        if deadline is not None and hasattr(source, "settimeout"):
            left = deadline - time.monotonic()
            if left <= 0:
                raise FrameDeadline(f"{got} of {n} {what} bytes arrived before the frame's deadline")
            source.settimeout(left)
            try:
                k = source.recv_into(view[got:], n - got)
            except TimeoutError:
                raise FrameDeadline(f"{got} of {n} {what} bytes arrived before the frame's deadline") from None
        elif hasattr(source, "recv_into"):
            k = source.recv_into(view[got:], n - got)
        elif hasattr(source, "readinto"):
            k = source.readinto(view[got:])
        else:
            chunk = source.read(n - got)
            k = len(chunk)
            view[got:got + k] = chunk
        if not k:  # 0 (EOF) or None (a non-blocking file with nothing ready: unsupported)
            if got == 0 and eof_ok:
                return None
            raise ConnectionClosed(f"peer closed after {got} of {n} {what} bytes")
        got += k
    return bytes(buf)


def read_frame(source: Any, max_payload: int = DEFAULT_MAX_PAYLOAD, *, deadline: float | None = None) -> Frame | None:
    """Read one frame from a blocking socket or binary file: exactly the header, then exactly the payload.

    Returns None on a clean EOF between frames and raises ``ConnectionClosed`` on EOF inside one. A
    bad magic, version or oversize length raises before any payload byte is read (``fatal``); an
    unknown message type raises after the payload is consumed, so the stream stays usable.

    ``deadline`` (a ``time.monotonic()`` instant) bounds the whole frame on a socket, however its bytes
    trickle in: past it ``FrameDeadline`` is raised and the stream is unusable (close it). Without a
    deadline the socket's own timeout applies to each read.
    """
    raw = _read_exactly(source, HEADER_SIZE, "header", eof_ok=True, deadline=deadline)
    if raw is None:
        return None
    msg_type, flags, seq, length = _parse_framing(raw, max_payload)
    payload = _read_exactly(source, length, "payload", eof_ok=False, deadline=deadline) if length else b""
    return Frame(Header(_known_type(msg_type, seq), flags, seq, length), payload)


def send_frame(sink: Any, frame: bytes) -> None:
    """Write a whole encoded frame to a socket (``sendall``) or a binary file (``write`` + ``flush``)."""
    if hasattr(sink, "sendall"):
        sink.sendall(frame)
    else:
        sink.write(frame)
        if hasattr(sink, "flush"):
            sink.flush()
