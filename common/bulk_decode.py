"""Many block payloads (imu, mag) decoded at once, in compiled code.

A live device sends one sample per message, hundreds per second per device; unpacking and
checking each in Python costs several times what navigating it does. ``decode_columns`` reads a
batch of payloads in one pass of a numba function over their joined bytes and gives their
columns, a row per sample. It accepts only what it checks completely: a msgpack map of the
kind's fields (``messages.FIELDS``) with ``v`` the schema version and ``n`` its number of
samples (1, or up to ``max_samples`` when asked, with device time not going back and counters
increasing inside it, as ``limits.check_message`` asks), every field of its kind and width,
floats finite and within ``limits.PHYSICAL_RANGE``, no field twice, no nil, ASCII strings, no
bytes after the map. Every other payload is marked for the general path
(``messages.decode`` then ``limits.check_message``), which decodes it or says what is wrong; so
a payload accepted here decodes there to the same values.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

from common import messages
from common.limits import DEFAULT_LIMITS, PHYSICAL_RANGE, Limits, check_message

KINDS = ("imu", "mag")
"""The block kinds read here: their fields are strings, integers and float columns."""

ROLE_VERSION, ROLE_TYPE, ROLE_COUNT, ROLE_STRING, ROLE_INTEGER, ROLE_COLUMN = range(6)
_LITTLE_ENDIAN = sys.byteorder == "little"
ROW_BYTES_AT_LEAST = 4
"""Fewer bytes than any sample of a block kind packs into (its time, counter and columns take
one byte each at the least): a payload of L bytes holds at most L // 4 samples."""


KEY_START, KEY_LENGTH, KEY_ROLE, KEY_WIDTH, KEY_FLOAT, KEY_FINITE, KEY_SLOT, KEY_REQUIRED = range(8)
"""Columns of a table's key rows: where its name lies in the name bytes and how long it is,
its role, width (0: one value per sample), whether it is stored as float, must be finite, its
first slot (in the float or integer store; a string's start and length take two integer slots
after the integers) and whether it is required."""


@dataclass(frozen=True)
class _Table:
    """One kind's keys as the parser reads them."""

    names: tuple[str, ...]
    keys: np.ndarray
    bound: np.ndarray
    key_bytes: np.ndarray
    type_bytes: np.ndarray
    n_floats: int
    n_ints: int
    columns: dict[str, tuple[bool, int, int]]
    """Each per-sample column by name: stored as float, its first slot, its width (0: one
    value per sample)."""
    time_slot: int
    """The float slot of device time, which may not go back inside a block (-1: none)."""
    counter_slot: int
    """The integer slot of the packet counter, which must increase inside a block (-1: none)."""


def _table(kind: str) -> _Table:
    """The parser's table of ``kind`` from the wire contract's field table."""
    rows: list[tuple[str, int, int, str, bool, float, bool]] = [
        (name, role, 0, "int", False, math.inf, True)
        for name, role in (("v", ROLE_VERSION), ("type", ROLE_TYPE), ("n", ROLE_COUNT))
    ]
    for spec in messages.FIELDS[kind]:
        if spec.per_sample and spec.kind in ("float", "int") and not isinstance(spec.width, tuple):
            role, store, width = ROLE_COLUMN, spec.kind, spec.width or 0
        elif not spec.per_sample and spec.kind == "str":
            role, store, width = ROLE_STRING, "str", 0
        elif not spec.per_sample and spec.kind == "int" and spec.width is None:
            role, store, width = ROLE_INTEGER, "int", 0
        else:
            raise ValueError(f"field {spec.name!r} of {kind!r} is not read in bulk")
        bound = PHYSICAL_RANGE.get(spec.name, math.inf)
        finite = spec.finite and store == "float"
        rows.append((spec.name, role, width, store, finite, bound, spec.required))
    sizes = {"float": 0, "int": 0, "str": 0}
    for _, _, width, store, *_ in rows[3:]:
        sizes[store] += 2 if store == "str" else max(width, 1)
    filled = {"float": 0, "int": 0, "str": sizes["int"]}
    encoded = [row[0].encode() for row in rows]
    keys = np.zeros((len(rows), 8), dtype=np.int64)
    start = 0
    for k, ((_, role, width, store, finite, _, required), name) in enumerate(
        zip(rows, encoded, strict=True)
    ):
        slot = 0
        if k >= 3:
            slot = filled[store]
            filled[store] += 2 if store == "str" else max(width, 1)
        keys[k] = (start, len(name), role, width, store == "float", finite, slot, required)
        start += len(name)
    columns = {
        row[0]: (bool(key[KEY_FLOAT]), int(key[KEY_SLOT]), int(key[KEY_WIDTH]))
        for row, key in zip(rows, keys, strict=True)
        if key[KEY_ROLE] == ROLE_COLUMN
    }
    return _Table(
        names=tuple(row[0] for row in rows),
        keys=keys,
        bound=np.array([row[5] for row in rows], dtype=np.float64),
        key_bytes=np.frombuffer(b"".join(encoded), dtype=np.uint8).copy(),
        type_bytes=np.frombuffer(kind.encode(), dtype=np.uint8).copy(),
        n_floats=sizes["float"],
        n_ints=sizes["int"] + sizes["str"],
        columns=columns,
        time_slot=columns["t_device"][1] if "t_device" in columns else -1,
        counter_slot=columns["counter"][1] if "counter" in columns else -1,
    )


@numba.njit(cache=True)
def _unsigned(buf, i, size):
    value = np.int64(0)
    for k in range(size):
        value = (value << 8) | np.int64(buf[i + k])
    return value


@numba.njit(cache=True)
def _number(buf, i, end, bits8, as_f8, bits4, as_f4):
    """(ok, is_integer, integer, float, next index) of the msgpack number at ``i``."""
    if i >= end:
        return False, False, np.int64(0), 0.0, i
    b = buf[i]
    if b <= 0x7F:
        return True, True, np.int64(b), 0.0, i + 1
    if b >= 0xE0:
        return True, True, np.int64(b) - 256, 0.0, i + 1
    if b == 0xCB or b == 0xCA:
        size = 8 if b == 0xCB else 4
        if i + 1 + size > end:
            return False, False, np.int64(0), 0.0, i
        bits = bits8 if size == 8 else bits4
        for k in range(size):
            bits[size - 1 - k if _LITTLE_ENDIAN else k] = buf[i + 1 + k]
        value = as_f8[0] if size == 8 else np.float64(as_f4[0])
        return True, False, np.int64(0), value, i + 1 + size
    if 0xCC <= b <= 0xD3:
        signed = b >= 0xD0
        size = 1 << (b - (0xD0 if signed else 0xCC))
        if i + 1 + size > end or (size == 8 and not signed and buf[i + 1] >= 0x80):
            return False, False, np.int64(0), 0.0, i
        value = _unsigned(buf, i + 1, size)
        if signed and size < 8 and value >= (np.int64(1) << (8 * size - 1)):
            value -= np.int64(1) << (8 * size)
        return True, True, value, 0.0, i + 1 + size
    return False, False, np.int64(0), 0.0, i


@numba.njit(cache=True)
def _length(buf, i, end, fix_low, fix_high, first_sized, smallest):
    """(length, next index) of a msgpack header of one family at ``i``: its fix form
    ``fix_low``..``fix_high`` (length in the low bits), then its sized forms from
    ``first_sized`` with lengths of ``smallest`` to 4 bytes; length -1 when the byte at ``i``
    is not of that family."""
    if i >= end:
        return np.int64(-1), i
    b = buf[i]
    if fix_low <= b <= fix_high:
        return np.int64(b - fix_low), i + 1
    step = np.int64(b) - first_sized
    size = smallest << step
    if step < 0 or size > 4 or i + 1 + size > end:
        return np.int64(-1), i
    return _unsigned(buf, i + 1, size), i + 1 + size


@numba.njit(cache=True)
def _string(buf, i, end):
    """(start, length, next index) of an ASCII msgpack string at ``i``; length -1 otherwise."""
    length, j = _length(buf, i, end, 0xA0, 0xBF, 0xD9, 1)
    if length < 0 or j + length > end:
        return j, np.int64(-1), i
    for k in range(j, j + length):
        if buf[k] >= 0x80:
            return j, np.int64(-1), i
    return j, length, j + length


@numba.njit(cache=True)
def _array(buf, i, end):
    return _length(buf, i, end, 0x90, 0x9F, 0xDC, 2)


@numba.njit(cache=True)
def _skip(buf, i, end):
    """The index after the value at ``i`` (numbers, nil, booleans, ASCII strings, arrays of
    those); -1 for anything else (maps, binary, extensions), left to the general path."""
    todo = 1
    while todo > 0:
        if i >= end:
            return -1
        todo -= 1
        b = buf[i]
        if b <= 0x7F or b >= 0xE0 or b == 0xC0 or b == 0xC2 or b == 0xC3:
            i += 1
        elif b == 0xCA:
            i += 5
        elif b == 0xCB:
            i += 9
        elif 0xCC <= b <= 0xCF:
            i += 1 + (1 << (b - 0xCC))
        elif 0xD0 <= b <= 0xD3:
            i += 1 + (1 << (b - 0xD0))
        elif 0xA0 <= b <= 0xBF or 0xD9 <= b <= 0xDB:
            _, length, i = _string(buf, i, end)
            if length < 0:
                return -1
        elif 0x90 <= b <= 0x9F or b == 0xDC or b == 0xDD:
            length, i = _array(buf, i, end)
            if length < 0:
                return -1
            todo += length
        else:
            return -1
    return i if i <= end else -1


@numba.njit(cache=True)
def _parse(
    buf, lengths, keys, bound, key_bytes, type_bytes, flags, floats, ints, patterns, starts,
    max_rows, time_slot, counter_slot,
):  # fmt: skip
    """Parse the payloads of ``lengths`` bytes each, one after another in ``buf``. Payload p
    takes rows starts[p]..starts[p + 1] - 1: its samples when accepted (at most ``max_rows``,
    and at most its length / ROW_BYTES_AT_LEAST), else one row, refused. Per row r of p:
    flags[r, 0] accepted, flags[r, 1 + k] key k present (also as bit k of patterns[r]), its
    float columns in floats[r], integers then string (start, length) pairs in ints[r] (the
    payload's own fields repeated on each of its rows). A payload of several samples must keep
    device time (float slot ``time_slot``) from going back and counters (integer slot
    ``counter_slot``) increasing, as limits.check_message asks. Returns how many payloads were
    accepted."""
    bits8 = np.zeros(8, dtype=np.uint8)
    bits4 = np.zeros(4, dtype=np.uint8)
    as_f8 = bits8.view(np.float64)
    as_f4 = bits4.view(np.float32)
    n_keys = len(keys)
    start = 0
    accepted = 0
    row0 = 0
    for p in range(len(lengths)):
        end = start + lengths[p]
        i = start
        start = end
        starts[p] = row0
        flags[row0, :] = False
        patterns[row0] = 0
        limit = min(max_rows, max(1, lengths[p] // ROW_BYTES_AT_LEAST))
        nrows = -1
        count = -1
        if i >= end or not (0x80 <= buf[i] <= 0x8F):
            row0 += 1
            continue
        entries = buf[i] & 0x0F
        i += 1
        good = True
        for _ in range(entries):
            name_at, name_len, i = _string(buf, i, end)
            if name_len < 0:
                good = False
                break
            k = -1
            for q in range(n_keys):
                if keys[q, KEY_LENGTH] == name_len:
                    same = True
                    for c in range(name_len):
                        if key_bytes[keys[q, KEY_START] + c] != buf[name_at + c]:
                            same = False
                            break
                    if same:
                        k = q
                        break
            if k < 0:
                i = _skip(buf, i, end)
                if i < 0:
                    good = False
                    break
                continue
            if flags[row0, 1 + k]:
                good = False
                break
            flags[row0, 1 + k] = True
            r = keys[k, KEY_ROLE]
            at_slot = keys[k, KEY_SLOT]
            if r == ROLE_VERSION or r == ROLE_COUNT or r == ROLE_INTEGER:
                ok, integer, value, _, i = _number(buf, i, end, bits8, as_f8, bits4, as_f4)
                if not ok or not integer or (r == ROLE_VERSION and value != 1):
                    good = False
                    break
                if r == ROLE_COUNT:
                    count = value
                elif r == ROLE_INTEGER:
                    ints[row0, at_slot] = value
            elif r == ROLE_TYPE or r == ROLE_STRING:
                at, length, i = _string(buf, i, end)
                if length < 0:
                    good = False
                    break
                if r == ROLE_TYPE:
                    if length != len(type_bytes):
                        good = False
                        break
                    for c in range(length):
                        if buf[at + c] != type_bytes[c]:
                            good = False
                    if not good:
                        break
                else:
                    ints[row0, at_slot] = at
                    ints[row0, at_slot + 1] = length
            else:
                rows, i = _array(buf, i, end)
                if rows < 1 or rows > limit or (nrows >= 0 and rows != nrows):
                    good = False
                    break
                nrows = rows
                w = keys[k, KEY_WIDTH]
                for j in range(rows):
                    if w > 0:
                        items, i = _array(buf, i, end)
                        if items != w:
                            good = False
                            break
                    for c in range(max(w, 1)):
                        ok, integer, value, real, i = _number(
                            buf, i, end, bits8, as_f8, bits4, as_f4
                        )
                        if not ok:
                            good = False
                            break
                        if keys[k, KEY_FLOAT]:
                            x = np.float64(value) if integer else real
                            if (keys[k, KEY_FINITE] and not np.isfinite(x)) or abs(x) > bound[k]:
                                good = False
                                break
                            floats[row0 + j, at_slot + c] = x
                        elif integer:
                            ints[row0 + j, at_slot + c] = value
                        else:
                            good = False
                            break
                    if not good:
                        break
                if not good:
                    break
        if good and (i != end or nrows < 1 or count != nrows):
            good = False
        pattern = np.int64(0)
        for q in range(n_keys):
            if flags[row0, 1 + q]:
                pattern |= np.int64(1) << q
            elif keys[q, KEY_REQUIRED]:
                good = False
        if good and nrows > 1:
            for j in range(1, nrows):
                if time_slot >= 0 and floats[row0 + j, time_slot] < floats[row0 + j - 1, time_slot]:
                    good = False
                if counter_slot >= 0:
                    if ints[row0 + j, counter_slot] <= ints[row0 + j - 1, counter_slot]:
                        good = False
        if not good:
            flags[row0, :] = False
            patterns[row0] = 0
            row0 += 1
            continue
        patterns[row0] = pattern
        flags[row0, 0] = True
        for j in range(1, nrows):
            flags[row0 + j, :] = flags[row0, :]
            patterns[row0 + j] = pattern
            for q in range(n_keys):
                role = keys[q, KEY_ROLE]
                if flags[row0, 1 + q] and (role == ROLE_INTEGER or role == ROLE_STRING):
                    slot = keys[q, KEY_SLOT]
                    ints[row0 + j, slot] = ints[row0, slot]
                    if role == ROLE_STRING:
                        ints[row0 + j, slot + 1] = ints[row0, slot + 1]
        accepted += 1
        row0 += nrows
    starts[len(lengths)] = row0
    return accepted


_TABLES = {kind: _table(kind) for kind in KINDS}


@dataclass(slots=True)
class Columns:
    """The columns of a batch of payloads of one kind, a row per sample: payload p's rows are
    ``rows(p)``; a payload not ``accepted`` has one row holding nothing (give it to
    ``messages.decode``). A payload's own fields (a string, an integer) are on each of its
    rows."""

    kind: str
    flags: np.ndarray
    floats: np.ndarray
    ints: np.ndarray
    buffer: bytes
    patterns: np.ndarray
    """Per row, which fields its payload carries, as the bits of one integer."""
    all_accepted: bool
    """Whether every payload was read here."""
    starts: np.ndarray
    """Per payload its first row, then the number of rows: (payloads + 1,)."""
    _made: dict[str, np.ndarray] = field(default_factory=dict, compare=False, repr=False)

    @property
    def accepted(self) -> np.ndarray:
        """Per payload, whether it was read here."""
        return self.flags[self.starts[:-1], 0]

    @property
    def ends(self) -> np.ndarray:
        """Per row, whether it is the last sample of its payload."""
        last = np.zeros(len(self.patterns), dtype=np.bool_)
        last[self.starts[1:] - 1] = True
        return last

    def rows(self, payload: int) -> range:
        """The rows of ``payload``."""
        return range(int(self.starts[payload]), int(self.starts[payload + 1]))

    def _key(self, name: str) -> np.ndarray:
        table = _TABLES[self.kind]
        return table.keys[table.names.index(name)]

    def column(self, name: str) -> np.ndarray:
        """A per-sample column: (rows,) or (rows, width), the dtype of its field."""
        found = _TABLES[self.kind].columns.get(name)
        if found is None:
            raise KeyError(f"{name!r} is not a column of {self.kind!r}")
        is_float, first, width = found
        store = self.floats if is_float else self.ints
        return store[:, first] if width == 0 else store[:, first : first + width]

    def contiguous(self, name: str) -> np.ndarray:
        """``column(name)`` as a C-contiguous array, made once: a run of rows of it is a
        C-contiguous slice. (The column of one row is one already.)"""
        array = self._made.get(name)
        if array is None:
            array = self.column(name)
            if len(array) > 1:
                array = np.ascontiguousarray(array)
            self._made[name] = array
        return array

    def has(self, name: str) -> np.ndarray:
        """Per payload, whether it carries field ``name``."""
        return self.flags[self.starts[:-1], 1 + _TABLES[self.kind].names.index(name)]

    def value(self, name: str, row: int) -> str | int:
        """A field that is not a column (a string or an integer) of the payload of ``row``."""
        key = self._key(name)
        slot = int(key[KEY_SLOT])
        if key[KEY_ROLE] == ROLE_INTEGER:
            return int(self.ints[row, slot])
        at, length = int(self.ints[row, slot]), int(self.ints[row, slot + 1])
        return self.buffer[at : at + length].decode("ascii")

    def texts(self, name: str) -> list[str]:
        """A string field that is not a column, per row: ``value(name, row)`` of every row in
        one pass (a row not accepted gives an empty string)."""
        key = self._key(name)
        if key[KEY_ROLE] != ROLE_STRING:
            raise KeyError(f"{name!r} is not a string field of {self.kind!r}")
        slot = int(key[KEY_SLOT])
        buffer = self.buffer
        spans = self.ints[:, slot : slot + 2].tolist()
        read = self.flags[:, 0].tolist()
        return [
            buffer[at : at + length].decode("ascii") if ok else ""
            for (at, length), ok in zip(spans, read, strict=True)
        ]

    def block(self, start: int, stop: int) -> messages.Message:
        """The accepted rows ``start``..``stop - 1`` as one block: columns joined, the other
        fields from the first. ValueError when an optional field is in some only."""
        pattern = int(self.patterns[start])
        if stop - start > 1 and not (self.patterns[start:stop] == pattern).all():
            raise ValueError("an optional field is in some of the samples only")
        values: dict[str, object] = {}
        for name, role, slot, end, is_float in _plan(self.kind, pattern):
            if role == ROLE_COLUMN:
                store = self.floats if is_float else self.ints
                cut = store[start:stop, slot] if end == 0 else store[start:stop, slot:end]
                values[name] = cut.copy()
            elif role == ROLE_INTEGER:
                values[name] = int(self.ints[start, slot])
            else:
                at, length = int(self.ints[start, slot]), int(self.ints[start, slot + 1])
                values[name] = self.buffer[at : at + length].decode("ascii")
        return messages.TYPES[self.kind](**values)


_PLANS: dict[tuple[str, int], tuple[tuple[str, int, int, int, bool], ...]] = {}


def _plan(kind: str, pattern: int) -> tuple[tuple[str, int, int, int, bool], ...]:
    """The fields a payload of ``kind`` with presence ``pattern`` carries: name, role, first
    slot, the slot after a row (columns of a width; 0 for one value), stored as float."""
    plan = _PLANS.get((kind, pattern))
    if plan is None:
        table = _TABLES[kind]
        rows = []
        for k, name in enumerate(table.names[3:], start=3):
            if pattern >> k & 1:
                key = table.keys[k]
                slot, width = int(key[KEY_SLOT]), int(key[KEY_WIDTH])
                rows.append(
                    (
                        name,
                        int(key[KEY_ROLE]),
                        slot,
                        slot + width if width else 0,
                        bool(key[KEY_FLOAT]),
                    )
                )
        plan = _PLANS[(kind, pattern)] = tuple(rows)
    return plan


def load() -> None:
    """Load the bulk reader's compiled code (numba's cache, or compiling it), about half a
    second on two cores, so that the first payloads a service reads do not wait for it."""
    for kind in KINDS:
        decode_columns([], kind)


def decode_columns(payloads: Sequence[bytes], kind: str, max_samples: int = 1) -> Columns:
    """Parse ``payloads`` (each one msgpack message) as ``kind`` blocks of at most
    ``max_samples`` samples (give limits.max_block's, as limits.check_message does); see the
    module docstring for what is accepted."""
    if kind not in _TABLES:
        raise ValueError(f"{kind!r} is not read in bulk; one of {', '.join(KINDS)}")
    table = _TABLES[kind]
    count = len(payloads)
    buffer = b"".join(payloads)
    lengths = np.array([len(p) for p in payloads], dtype=np.int64)
    if max_samples > 1:
        capacity = int(np.minimum(max_samples, np.maximum(1, lengths // ROW_BYTES_AT_LEAST)).sum())
    else:
        capacity = count
    flags = np.empty((capacity, 1 + len(table.names)), dtype=np.bool_)
    floats = np.empty((capacity, table.n_floats))
    ints = np.empty((capacity, table.n_ints), dtype=np.int64)
    patterns = np.empty(capacity, dtype=np.int64)
    starts = np.empty(count + 1, dtype=np.int64)
    buf = np.frombuffer(buffer, dtype=np.uint8)
    accepted = _parse(
        buf, lengths, table.keys, table.bound, table.key_bytes, table.type_bytes,
        flags, floats, ints, patterns, starts, max(1, max_samples), table.time_slot,
        table.counter_slot,
    )  # fmt: skip
    used = int(starts[count]) if count else 0
    if used < capacity:
        flags, floats, ints, patterns = flags[:used], floats[:used], ints[:used], patterns[:used]
    return Columns(kind, flags, floats, ints, buffer, patterns, accepted == count, starts)


def decode_each(
    payloads: Sequence[bytes], kind: str, limits: Limits = DEFAULT_LIMITS
) -> tuple[Columns, list[range | messages.Message | messages.PayloadError]]:
    """Every payload read: one bulk pass (``decode_columns``, blocks of up to
    ``limits.max_block`` samples) and, per payload, its rows there when accepted, else its
    block decoded and checked alone (``messages.decode``, ``limits.check_message``), else the
    reason it was refused."""
    columns = decode_columns(payloads, kind, limits.max_block.get(kind, 1))
    starts = columns.starts.tolist()
    if columns.all_accepted:
        return columns, [range(a, b) for a, b in zip(starts[:-1], starts[1:], strict=True)]
    results: list[range | messages.Message | messages.PayloadError] = []
    for index, (payload, accepted) in enumerate(
        zip(payloads, columns.accepted.tolist(), strict=True)
    ):
        if accepted:
            results.append(range(starts[index], starts[index + 1]))
            continue
        try:
            block = messages.decode(payload, kind)
            check_message(block, limits)
            results.append(block)
        except messages.PayloadError as exc:
            results.append(exc)
    return columns, results


def decode_blocks(
    entries: Sequence[tuple[str, bytes]], kind: str, limits: Limits = DEFAULT_LIMITS
) -> tuple[list[tuple[str, messages.Message]], list[tuple[str, messages.PayloadError]]]:
    """The payloads of ``entries`` ((key, payload) in arrival order) as blocks per key, in the
    order of each key's first payload (``decode_each``): a key's consecutive rows joined into
    one block where ``limits.check_message`` takes the join (else one block per payload). Also
    the payloads refused, each with its key and the reason."""
    by_key: dict[str, list[bytes]] = {}
    for key, payload in entries:
        by_key.setdefault(key, []).append(payload)
    columns, results = decode_each([p for ps in by_key.values() for p in ps], kind, limits)
    blocks: list[tuple[str, messages.Message]] = []
    refused: list[tuple[str, messages.PayloadError]] = []
    index = 0
    for key, payloads in by_key.items():
        run: list[range] = []
        for result in results[index : index + len(payloads)]:
            if type(result) is range:
                run.append(result)
                continue
            blocks.extend((key, block) for block in _joined(columns, run, limits))
            run = []
            if isinstance(result, messages.PayloadError):
                refused.append((key, result))
            else:
                blocks.append((key, result))
        index += len(payloads)
        blocks.extend((key, block) for block in _joined(columns, run, limits))
    return blocks, refused


def _joined(columns: Columns, run: list[range], limits: Limits) -> list[messages.Message]:
    """The accepted payloads of ``run`` (their rows, consecutive) as one block, or one block
    each when they do not join."""
    if not run:
        return []
    start, stop = run[0].start, run[-1].stop
    if len(run) > 1:
        try:
            block = columns.block(start, stop)
            check_message(block, limits)
            return [block]
        except (messages.PayloadError, ValueError):
            pass
    return [columns.block(rows.start, rows.stop) for rows in run]
