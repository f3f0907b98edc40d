"""The fixed byte layout of build_tfds's records, and `BatchReader`, which reads them fast.

Records are `tf.train.Example`s with one raw-bytes feature per field
(`Tensor(encoding=BYTES)`: exact for every dtype, float64 and bool included). Every field
has a fixed size, so every record has the same layout: a constant prefix before each
field's bytes. `RecordLayout` writes a chunk of windows as one (windows, record bytes)
uint8 array by placing the prefixes and each field's bytes at fixed columns (no Python
work per window), and `BatchReader` reads a batch back the same way, checking the
prefixes, with a protobuf parse as the fallback for records of any other layout.
tensorflow_datasets is imported only where a TFDS source is at hand (it takes seconds).
"""

from __future__ import annotations

import numpy as np

Specs = dict[str, tuple[tuple[int, ...], np.dtype]]


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | 0x80 if n else b)
        if not n:
            return bytes(out)


def _field(tag: int, payload_len: int) -> bytes:
    """Protobuf key (length-delimited field `tag`) and length."""
    return bytes([tag << 3 | 2]) + _varint(payload_len)


class RecordLayout:
    """The fixed byte layout of one window's tf.train.Example (see the module docstring).

    Example{features(1): Features{feature(1): map entry{key(1): name, value(2):
    Feature{bytes_list(1): BytesList{value(1): raw}}}}}, one entry per field in sorted
    name order.
    """

    def __init__(self, specs: Specs):
        self.fields = sorted(specs)
        self.specs = {k: (tuple(specs[k][0]), np.dtype(specs[k][1])) for k in self.fields}
        self.sizes = {k: int(np.prod(shape, dtype=np.int64)) * dt.itemsize
                      for k, (shape, dt) in self.specs.items()}
        entries = []
        for k in self.fields:
            raw = self.sizes[k]
            blist = _field(1, raw)  # BytesList.value
            feature = _field(1, len(blist) + raw)  # Feature.bytes_list
            key = _field(1, len(k.encode())) + k.encode()
            value = _field(2, len(feature) + len(blist) + raw)
            entry_len = len(key) + len(value) + len(feature) + len(blist) + raw
            entries.append((_field(1, entry_len) + key + value + feature + blist, raw))
        features_len = sum(len(p) + r for p, r in entries)
        # The record with every field's bytes zero: the constant prefixes in place.
        parts = [_field(1, features_len)]  # Example.features
        self.offsets: dict[str, int] = {}
        pos = len(parts[0])
        for k, (prefix, raw) in zip(self.fields, entries, strict=True):
            parts += [prefix, bytes(raw)]
            self.offsets[k] = pos + len(prefix)
            pos += len(prefix) + raw
        self.template = np.frombuffer(b"".join(parts), np.uint8)
        self.length = len(self.template)
        self._mask = np.ones(self.length, bool)  # True on the constant bytes
        for k in self.fields:
            self._mask[self.offsets[k]:self.offsets[k] + self.sizes[k]] = False

    def encode(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """(windows, length) uint8: one serialized Example per row."""
        n = len(arrays[self.fields[0]])
        out = np.broadcast_to(self.template, (n, self.length)).copy()
        for k in self.fields:
            shape, dt = self.specs[k]
            a = np.ascontiguousarray(arrays[k], dtype=dt)
            if a.shape != (n, *shape):
                raise ValueError(f"field {k!r}: got {a.shape}, expected {(n, *shape)}")
            out[:, self.offsets[k]:self.offsets[k] + self.sizes[k]] = \
                a.reshape(n, -1).view(np.uint8)
        return out

    def decode(self, records: list[bytes]) -> dict[str, np.ndarray] | None:
        """The batch as arrays, or None where a record is not of this layout."""
        n = len(records)
        if any(len(r) != self.length for r in records):
            return None
        buf = np.frombuffer(b"".join(records), np.uint8).reshape(n, self.length)
        if n and not (buf[:, self._mask] == self.template[self._mask]).all():
            return None
        return {k: np.ascontiguousarray(buf[:, self.offsets[k]:self.offsets[k] + self.sizes[k]])
                .view(self.specs[k][1]).reshape(n, *self.specs[k][0]) for k in self.fields}


class BatchReader:
    """Reads a batch of windows from a TFDS source of raw-bytes tensors, fast.

    `reader(indices)` -> {field: array (len(indices), *shape)}, equal to stacking
    `source[i]` but without tfds's per-feature Python decoding (~15x faster): the
    serialized records come from the source's ArrayRecord reader in one call, each
    tf.train.Example is parsed once (C protobuf), and every field's bytes are joined and
    viewed as one array; records in `build_tfds`'s fixed layout skip the parse and are
    sliced at fixed offsets (`RecordLayout`). Only for sources whose features are all
    fixed-shape `Tensor(encoding=BYTES)` (what `build_tfds` writes);
    `BatchReader.supports(source)`.
    """

    def __init__(self, source):
        if not self.supports(source):
            raise ValueError(f"{source!r} is not a raw-bytes fixed-shape TFDS source")
        self.source = source
        self.specs = {name: (tuple(f.shape), np.dtype(f.np_dtype))
                      for name, f in source.dataset_info.features.items()}
        self._layout = RecordLayout(self.specs)

    @staticmethod
    def supports(source) -> bool:
        # why: tensorflow_datasets takes seconds to import; a TFDS source has loaded it
        import tensorflow_datasets as tfds

        info = getattr(source, "dataset_info", None)
        if info is None or not hasattr(source, "data_source"):
            return False
        if getattr(source, "decoders", None):
            return False
        try:
            feats = dict(info.features.items())
        except AttributeError:
            return False
        return all(
            isinstance(f, tfds.features.Tensor)
            and f._encoding == tfds.features.Encoding.BYTES
            and all(isinstance(d, int) for d in f.shape)
            for f in feats.values()
        )

    def __call__(self, indices) -> dict[str, np.ndarray]:
        # why: the protobuf module is needed only for records off the fixed layout
        from tensorflow_datasets.proto import tf_example_pb2

        keys = [int(i) for i in indices]
        records = self._read_raw(keys)
        if len(records) != len(keys):
            raise IndexError(f"asked for {len(keys)} records, got {len(records)}")
        fast = self._layout.decode(records)  # build_tfds's fixed layout: no parsing
        if fast is not None:
            return fast
        chunks: dict[str, list[bytes]] = {name: [] for name in self.specs}
        ex = tf_example_pb2.Example()
        for rec in records:
            ex.ParseFromString(rec)
            feat = ex.features.feature
            for name, parts in chunks.items():
                parts.append(feat[name].bytes_list.value[0])
        n = len(keys)
        return {name: np.frombuffer(bytearray().join(chunks[name]), dtype).reshape(n, *shape)
                for name, (shape, dtype) in self.specs.items()}

    def _read_raw(self, keys: list[int]) -> list[bytes]:
        """Serialized records. array_record's public `__getitems__` starts a thread pool
        per call (~4 ms per batch of 64 here); reading each shard's reader directly is
        ~1 ms. Private array_record API, so any mismatch falls back to the public call."""
        ds = self.source.data_source
        try:
            per_reader = ds._split_keys_per_reader(keys)
            out: list = [None] * len(keys)
            for reader_idx, pos_idx in per_reader.items():
                ds._ensure_reader_exists(reader_idx)
                positions = [p for p, _ in pos_idx]
                for rec, (_, i) in zip(ds._readers[reader_idx].read(positions), pos_idx,
                                       strict=True):
                    out[i] = rec
            return out
        except (AttributeError, TypeError):
            return ds.__getitems__(keys)
