"""TFRecord files of `tf.train.Example` records, read and written without TensorFlow.

Framing of every record (all integers little-endian):

    uint64 length | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)

with masked_crc32c(x) = rotate_right(crc32c(x), 15) + 0xA282EAD8 (mod 2**32). CRC32C comes from the
`crc32c` package (C, hardware-accelerated where the CPU allows; a pure-Python table loop would take
seconds per shard of real data).

`tf.train.Example` is parsed with `protobuf`: the six message types of TensorFlow's example.proto /
feature.proto are declared below as a FileDescriptorProto in a private descriptor pool, so nothing
clashes with a TensorFlow installed beside us.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import crc32c
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message, message_factory

from unilact.errors import DatasetError

_MASK_DELTA = 0xA282EAD8
_HEADER = 12  # uint64 length + uint32 crc
_FOOTER = 4

Values = list[bytes] | np.ndarray


# ---------------------------------------------------------------- framing


def masked_crc(data: bytes) -> int:
    """The masked CRC32C that TFRecord stores after the length and after the data."""
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def frame_record(data: bytes) -> bytes:
    """Raw record bytes -> the bytes TFRecord stores for it."""
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data))


class RecordCorrupt(DatasetError):
    """A record whose data fails its CRC; the framing is intact, so later records are still readable."""


def _read_header(f, path: Path, index: int, offset: int) -> int | None:
    """-> data length of the record at `offset`, None at a clean end of file."""
    header = f.read(_HEADER)
    if not header:
        return None
    where = f"{path}: record {index} at byte {offset}"
    if len(header) < _HEADER:
        raise DatasetError(f"{where}: truncated header ({len(header)} of {_HEADER} bytes)")
    length_bytes, (length_crc,) = header[:8], struct.unpack("<I", header[8:])
    if masked_crc(length_bytes) != length_crc:
        raise DatasetError(f"{where}: length CRC mismatch (file corrupt or not a TFRecord)")
    return struct.unpack("<Q", length_bytes)[0]


def _read_body(f, path: Path, index: int, offset: int, length: int) -> bytes:
    where = f"{path}: record {index} at byte {offset}"
    body = f.read(length + _FOOTER)
    if len(body) < length + _FOOTER:
        raise DatasetError(f"{where}: truncated (header says {length} data bytes, {max(0, len(body) - 4)} present)")
    data, (data_crc,) = body[:length], struct.unpack("<I", body[length:])
    if masked_crc(data) != data_crc:
        raise RecordCorrupt(f"{where}: data CRC mismatch ({length} bytes)")
    return data


def iter_records(path: str | Path, errors: list[str] | None = None) -> Iterator[tuple[int, int, bytes]]:
    """Yield (record index, byte offset, data) for every record of a TFRecord file.

    With `errors=None` any problem raises DatasetError. With a list, problems are appended to it
    instead: a record with a bad data CRC is skipped, while truncation or a bad length CRC (the
    framing is lost) ends the file.
    """
    path = Path(path)
    with open(path, "rb") as f:
        index, offset = 0, 0
        while True:
            try:
                length = _read_header(f, path, index, offset)
                if length is None:
                    return
                data = _read_body(f, path, index, offset, length)
            except RecordCorrupt as e:
                if errors is None:
                    raise
                errors.append(str(e))
                data = None
            except DatasetError as e:
                if errors is None:
                    raise
                errors.append(str(e))
                return
            if data is not None:
                yield index, offset, data
            index, offset = index + 1, offset + _HEADER + length + _FOOTER


def read_record(path: str | Path, offset: int, index: int = 0) -> bytes:
    """The data of the one record starting at byte `offset` (CRCs checked); `index` is for messages."""
    path = Path(path)
    with open(path, "rb") as f:
        f.seek(offset)
        length = _read_header(f, path, index, offset)
        if length is None:
            raise DatasetError(f"{path}: record {index} at byte {offset}: past the end of the file")
        return _read_body(f, path, index, offset, length)


# ---------------------------------------------------------------- tf.train.Example


def _example_classes() -> dict[str, type]:
    """Build the tensorflow.{Example, Features, Feature, BytesList, FloatList, Int64List} classes."""
    f = descriptor_pb2.FieldDescriptorProto
    proto = descriptor_pb2.FileDescriptorProto(name="unilact/tf_example.proto", package="tensorflow", syntax="proto3")

    def msg(name: str, *fields: tuple) -> descriptor_pb2.DescriptorProto:
        m = proto.message_type.add(name=name)
        for fname, number, ftype, label, type_name in fields:
            field = m.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                field.type_name = type_name
        return m

    rep, opt = f.LABEL_REPEATED, f.LABEL_OPTIONAL
    msg("BytesList", ("value", 1, f.TYPE_BYTES, rep, None))
    msg("FloatList", ("value", 1, f.TYPE_FLOAT, rep, None)).field[0].options.packed = True
    msg("Int64List", ("value", 1, f.TYPE_INT64, rep, None)).field[0].options.packed = True
    feature = msg(
        "Feature",
        ("bytes_list", 1, f.TYPE_MESSAGE, opt, ".tensorflow.BytesList"),
        ("float_list", 2, f.TYPE_MESSAGE, opt, ".tensorflow.FloatList"),
        ("int64_list", 3, f.TYPE_MESSAGE, opt, ".tensorflow.Int64List"),
    )
    feature.oneof_decl.add(name="kind")
    for field in feature.field:
        field.oneof_index = 0
    features = msg("Features", ("feature", 1, f.TYPE_MESSAGE, rep, ".tensorflow.Features.FeatureEntry"))
    entry = features.nested_type.add(name="FeatureEntry")  # what `map<string, Feature>` compiles to
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, type=f.TYPE_STRING, label=opt)
    entry.field.add(name="value", number=2, type=f.TYPE_MESSAGE, label=opt, type_name=".tensorflow.Feature")
    msg("Example", ("features", 1, f.TYPE_MESSAGE, opt, ".tensorflow.Features"))

    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    names = ("Example", "Features", "Feature", "BytesList", "FloatList", "Int64List")
    return {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"tensorflow.{n}")) for n in names}


_CLASSES = _example_classes()
Example = _CLASSES["Example"]


class ParsedExample:
    """Read access to a parsed tf.train.Example; values become numpy / lists only when asked for."""

    def __init__(self, msg):
        self._map = msg.features.feature

    def keys(self) -> list[str]:
        return sorted(self._map)

    def __contains__(self, key: str) -> bool:
        return key in self._map

    def kind(self, key: str) -> str | None:
        """-> 'bytes_list' | 'float_list' | 'int64_list', or None for an empty Feature."""
        return self._map[key].WhichOneof("kind")

    def size(self, key: str) -> int:
        """Number of values of `key` (without converting them)."""
        kind = self.kind(key)
        return len(getattr(self._map[key], kind).value) if kind else 0

    def __getitem__(self, key: str) -> Values:
        feature = self._map[key]
        kind = feature.WhichOneof("kind")
        if kind == "bytes_list":
            return list(feature.bytes_list.value)
        if kind == "float_list":
            return np.array(feature.float_list.value, np.float32)
        if kind == "int64_list":
            return np.array(feature.int64_list.value, np.int64)
        return np.zeros(0, np.float32)

    def to_dict(self) -> dict[str, Values]:
        return {k: self[k] for k in self.keys()}


def parse_example(data: bytes, where: str = "record") -> ParsedExample:
    """Serialized tf.train.Example -> ParsedExample; DatasetError (naming `where`) if it is not one."""
    msg = Example()
    try:
        msg.ParseFromString(data)
    except message.DecodeError as e:
        raise DatasetError(f"{where}: not a tf.train.Example ({e})") from None
    return ParsedExample(msg)


def encode_example(features: dict[str, Values | bytes | str | list]) -> bytes:
    """{key: values} -> serialized tf.train.Example.

    bytes / str (or lists of them) become a BytesList, integer and bool arrays an Int64List, float
    arrays a FloatList (flattened, so (T, A) goes in row-major as TFDS stores it). An empty list is
    written as an empty FloatList.
    """
    msg = Example()
    for key, values in features.items():
        feature = msg.features.feature[key]
        if isinstance(values, bytes | str):
            values = [values]
        if isinstance(values, list) and values and isinstance(values[0], bytes | str):
            feature.bytes_list.value.extend(v.encode() if isinstance(v, str) else v for v in values)
            continue
        arr = np.asarray(values).reshape(-1)
        if arr.dtype.kind in "biu":
            feature.int64_list.value.extend(arr.astype(np.int64).tolist())
        elif arr.dtype.kind == "f" or arr.size == 0:
            feature.float_list.value.extend(arr.astype(np.float32).tolist())
        else:
            raise TypeError(f"feature {key!r}: cannot store dtype {arr.dtype} in a tf.train.Example")
    return msg.SerializeToString()


def write_tfrecord(path: str | Path, examples: Iterable[dict | bytes]) -> int:
    """Write examples (feature dicts, or already-serialized bytes) as one TFRecord file; -> records written."""
    count = 0
    with open(path, "wb") as f:
        for ex in examples:
            f.write(frame_record(ex if isinstance(ex, bytes) else encode_example(ex)))
            count += 1
    return count
