"""The validating codec under every message: field specs, the `Record` base, `DecodeError`.

Every message is a frozen keyword-only dataclass whose fields carry a `Spec`; the same specs
normalise and validate values in `__post_init__` and convert them to and from the wire. Arrays
travel as `{"dtype": "<f4", "shape": [N], "data": <little-endian bytes>}`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import numpy.typing as npt

MAX_ARRAY_ELEMENTS = 1 << 20  # bounds memory taken by one decoded array
SMALL_ARRAY = 16  # arrays up to this size are checked with Python floats
MAX_LIST_LEN = 4096
MAX_STR_LEN = 256
MAX_MAP_LEN = 256
MAX_INT = (1 << 63) - 1
ORTHONORMAL_TOL = 1e-6
UNIT_VECTOR_TOL = 1e-3  # float32 directions

ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")  # usable as one key chunk
SOURCE_RE = re.compile(r"[A-Za-z0-9_.:/\-]{1,128}")
_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class DecodeError(ValueError):
    """Bytes that are not a valid message; the text names the field path."""


def _tname(value: object) -> str:
    return type(value).__name__


def _short(value: object, limit: int = 60) -> str:
    """repr() cut to `limit` characters, so hostile input cannot flood error messages."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------- specs


class Spec:
    """How one field is normalised (`check`) and moved to and from msgpack."""

    def check(self, value: Any, path: str) -> Any:
        raise NotImplementedError

    def to_wire(self, value: Any) -> Any:
        return value

    def from_wire(self, obj: Any, path: str) -> Any:
        return obj

    def check_decoded(self, value: Any, path: str) -> Any:
        """`check` of what `from_wire` returned (a spec may skip what decoding ensured)."""
        return self.check(value, path)


_INT_TYPES = (int, np.integer)
_NUMBER_TYPES = (int, float, np.integer, np.floating)


@dataclass(frozen=True)
class Int(Spec):
    lo: int = 0
    hi: int = MAX_INT

    def check(self, value: Any, path: str) -> int:
        if type(value) is int and self.lo <= value <= self.hi:  # the common case
            return value
        if isinstance(value, bool) or not isinstance(value, _INT_TYPES):
            raise ValueError(f"{path}: expected int, got {_tname(value)}")
        v = int(value)
        if not self.lo <= v <= self.hi:
            raise ValueError(f"{path}: {v} out of range [{self.lo}, {self.hi}]")
        return v


@dataclass(frozen=True)
class Float(Spec):
    lo: float = -math.inf
    hi: float = math.inf
    allow_inf: bool = False  # +inf only

    def check(self, value: Any, path: str) -> float:
        if type(value) is float and math.isfinite(value) and self.lo <= value <= self.hi:
            return value  # the common case
        if isinstance(value, bool) or not isinstance(value, _NUMBER_TYPES):
            raise ValueError(f"{path}: expected float, got {_tname(value)}")
        v = float(value)
        if math.isnan(v) or (math.isinf(v) and not (self.allow_inf and v > 0)):
            raise ValueError(f"{path}: non-finite value {v}")
        if not self.lo <= v <= self.hi:
            raise ValueError(f"{path}: {v} out of range [{self.lo}, {self.hi}]")
        return v


@dataclass(frozen=True)
class Bool(Spec):
    def check(self, value: Any, path: str) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise ValueError(f"{path}: expected bool, got {_tname(value)}")
        return bool(value)


@dataclass(frozen=True)
class Str(Spec):
    pattern: re.Pattern[str] | None = None
    choices: tuple[str, ...] = ()
    max_len: int = MAX_STR_LEN

    def check(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise ValueError(f"{path}: expected str, got {_tname(value)}")
        if len(value) > self.max_len:
            raise ValueError(f"{path}: longer than {self.max_len} characters")
        if self.choices and value not in self.choices:
            raise ValueError(f"{path}: {_short(value)} not one of {', '.join(self.choices)}")
        if self.pattern is not None and not self.pattern.fullmatch(value):
            raise ValueError(f"{path}: {_short(value)} does not match {self.pattern.pattern}")
        return value


ID = Str(pattern=ID_RE)
SOURCE = Str(pattern=SOURCE_RE)
_INT = Int()
_FLOAT = Float()
_MAP_KEY = Str(max_len=64)
_MAP_STR = Str(max_len=1024)


@dataclass(frozen=True)
class Optional(Spec):
    inner: Spec

    def check(self, value: Any, path: str) -> Any:
        return None if value is None else self.inner.check(value, path)

    def to_wire(self, value: Any) -> Any:
        return None if value is None else self.inner.to_wire(value)

    def from_wire(self, obj: Any, path: str) -> Any:
        return None if obj is None else self.inner.from_wire(obj, path)

    def check_decoded(self, value: Any, path: str) -> Any:
        return None if value is None else self.inner.check_decoded(value, path)


@dataclass(frozen=True)
class Array(Spec):
    """A numpy array of one dtype; `shape` entries of None accept any length >= min_len."""

    dtype: str  # little-endian numpy dtype string, e.g. "<f4"
    shape: tuple[int | None, ...]
    min_len: int = 1
    ranges: bool = False  # range readings: +inf (no return) and NaN (invalid) allowed, >= 0
    lo: float = -math.inf
    hi: float = math.inf
    _wire_dtype: np.dtype[Any] = dataclasses.field(init=False, repr=False, compare=False)
    _native_dtype: np.dtype[Any] = dataclasses.field(init=False, repr=False, compare=False)
    # a small array of fixed shape (a 3-vector, a rotation) has a fast path: its shape, its
    # wire shape and byte count, or None for every other array
    _fixed: tuple[tuple[int, ...], list[int], int] | None = dataclasses.field(
        init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # the numpy dtypes, made once per spec
        object.__setattr__(self, "_wire_dtype", np.dtype(self.dtype))
        object.__setattr__(self, "_native_dtype", np.dtype(self.dtype).newbyteorder("="))
        fixed = None
        if (all(d is not None and d > 1 for d in self.shape) and not self.ranges
                and self._native_dtype == self._wire_dtype):
            dims = tuple(d for d in self.shape if d is not None)
            size = math.prod(dims)
            if size <= SMALL_ARRAY and size >= self.min_len:
                fixed = (dims, list(dims), size * self._wire_dtype.itemsize)
        object.__setattr__(self, "_fixed", fixed)

    @property
    def kind_name(self) -> str:
        return {"<f4": "float32", "<f8": "float64"}[self.dtype]

    def check(self, value: Any, path: str) -> npt.NDArray[Any]:
        native = self._native_dtype
        fixed = self._fixed
        if (fixed is not None and type(value) is np.ndarray and value.dtype == native
                and value.shape == fixed[0]):  # the common case, without numpy reductions
            self._check_floats(value.ravel().tolist(), path)
            arr = value.copy()
            arr.setflags(write=False)
            return arr
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "fiu":
                raise ValueError(f"{path}: expected {self.kind_name} array, got {value.dtype}")
            src = value
        elif isinstance(value, list | tuple):
            try:
                src = np.array(value, dtype=np.float64)
            except (TypeError, ValueError, OverflowError) as e:
                raise ValueError(f"{path}: expected {self.kind_name} array: {e}") from None
        else:
            raise ValueError(f"{path}: expected {self.kind_name} array, got {_tname(value)}")
        self._check_shape(src.shape, path)
        if src.dtype == native:  # no conversion, so nothing can overflow
            arr = src.copy() if src is value else src  # a list's array is already our own
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                arr = np.array(src, dtype=native, copy=True)
            if np.any(np.isfinite(src) & ~np.isfinite(arr)):
                raise ValueError(f"{path}: value overflows {self.kind_name}")
        self._check_values(arr, path)
        arr.setflags(write=False)
        return arr

    def _check_shape(self, shape: tuple[int, ...], path: str) -> None:
        ok = len(shape) == len(self.shape) and all(
            got >= self.min_len if exp is None else got == exp
            for got, exp in zip(shape, self.shape, strict=True))
        if not ok:
            want = "(" + ", ".join("N" if s is None else str(s) for s in self.shape) + ")"
            raise ValueError(f"{path}: expected shape {want}, got {shape}")

    def check_decoded(self, value: Any, path: str) -> Any:
        # from_wire's array is a read-only view of the immutable payload bytes, already of this
        # dtype and shape: only its values need checking, no copy
        if (isinstance(value, np.ndarray) and not value.flags.writeable
                and value.dtype == self._native_dtype):
            if self._fixed is not None and value.shape == self._fixed[0]:
                self._check_floats(value.ravel().tolist(), path)
            else:
                self._check_values(value, path)
            return value
        return self.check(value, path)

    def _check_floats(self, vals: list[float], path: str) -> None:
        """The value checks of a small array, on its elements as Python floats."""
        # a nan or inf makes the sum so (a finite sum proves all finite; else look closer)
        if not math.isfinite(sum(vals)) and not all(math.isfinite(v) for v in vals):
            raise ValueError(f"{path}: non-finite value")
        if vals and (min(vals) < self.lo or max(vals) > self.hi):
            raise ValueError(f"{path}: value out of range [{self.lo}, {self.hi}]")

    def _check_values(self, arr: npt.NDArray[Any], path: str) -> None:
        if arr.size <= SMALL_ARRAY and not self.ranges:  # plain floats beat numpy here
            self._check_floats(arr.ravel().tolist(), path)
            return
        if self.ranges and arr.size <= SMALL_ARRAY:  # a rangefinder's few rays
            negative = [v for v in arr.ravel().tolist() if v < 0.0]  # nan is not
            if negative:
                if -math.inf in negative:
                    raise ValueError(f"{path}: -inf range")
                raise ValueError(f"{path}: negative range {min(negative)}")
            return
        if self.ranges:
            if np.any(np.isneginf(arr)):
                raise ValueError(f"{path}: -inf range")
            finite = arr[np.isfinite(arr)]
            if finite.size and float(finite.min()) < 0.0:
                raise ValueError(f"{path}: negative range {float(finite.min())}")
            return
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{path}: non-finite value")
        if arr.size and (float(arr.min()) < self.lo or float(arr.max()) > self.hi):
            raise ValueError(f"{path}: value out of range [{self.lo}, {self.hi}]")

    def to_wire(self, value: Any) -> Any:
        arr = np.ascontiguousarray(value, dtype=np.dtype(self.dtype))
        return {"dtype": self.dtype, "shape": list(arr.shape), "data": arr.tobytes()}

    def from_wire(self, obj: Any, path: str) -> Any:
        fixed = self._fixed
        if fixed is not None and type(obj) is dict and len(obj) == 3:
            # the common case: exactly this dtype and fixed shape (ints, not floats or bools)
            shape, data = obj.get("shape"), obj.get("data")
            if (obj.get("dtype") == self.dtype and type(shape) is list and shape == fixed[1]
                    and all(type(d) is int for d in shape)
                    and type(data) is bytes and len(data) == fixed[2]):
                a = np.frombuffer(data, dtype=self._wire_dtype)
                return a if len(fixed[0]) == 1 else a.reshape(fixed[0])
        if not isinstance(obj, dict) or len(obj) != 3 or not _ARRAY_KEYS.issuperset(obj):
            raise ValueError(f"{path}: expected {self.kind_name} array (map of dtype, shape, "
                             "data)")
        dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
        if dtype != self.dtype:
            raise ValueError(f"{path}: expected {self.kind_name} array ({self.dtype}), got "
                             f"dtype {_short(dtype)}")
        if (
            not isinstance(shape, list)
            or len(shape) > 8
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
        ):
            raise ValueError(f"{path}: expected {self.kind_name} array, bad shape "
                             f"{_short(shape)}")
        n = math.prod(shape)
        if n > MAX_ARRAY_ELEMENTS:
            raise ValueError(f"{path}: {n} elements exceed {MAX_ARRAY_ELEMENTS}")
        self._check_shape(tuple(shape), path)
        wire = self._wire_dtype
        if not isinstance(data, bytes) or len(data) != n * wire.itemsize:
            raise ValueError(f"{path}: expected {self.kind_name} array, data length does not "
                             f"match shape {shape}")
        return np.frombuffer(data, dtype=wire).reshape(shape)


def vec3(lo: float = -1e7, hi: float = 1e7) -> Array:
    return Array("<f8", (3,), lo=lo, hi=hi)


@dataclass(frozen=True)
class Rotation(Spec):
    """A 3x3 float64 rotation matrix: orthonormal within ORTHONORMAL_TOL, determinant +1."""

    array: Array = Array("<f8", (3, 3), lo=-1.0 - ORTHONORMAL_TOL, hi=1.0 + ORTHONORMAL_TOL)

    def check(self, value: Any, path: str) -> F64:
        return self._check_rotation(self.array.check(value, path), path)

    def check_decoded(self, value: Any, path: str) -> F64:
        return self._check_rotation(self.array.check_decoded(value, path), path)

    @staticmethod
    def _check_rotation(r: F64, path: str) -> F64:
        # nine plain floats: numpy's per-call cost is most of the work on a 3x3 matrix
        a, b, c, d, e, f, g, h, i = r.ravel().tolist()
        cols = ((a, d, g), (b, e, h), (c, f, i))
        for j in range(3):
            for k in range(j, 3):
                p, q = cols[j], cols[k]
                dot = p[0] * q[0] + p[1] * q[1] + p[2] * q[2]
                if abs(dot - (1.0 if j == k else 0.0)) > ORTHONORMAL_TOL:
                    raise ValueError(f"{path}: not orthonormal within {ORTHONORMAL_TOL}")
        if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0.0:
            raise ValueError(f"{path}: determinant -1 (a reflection, not a rotation)")
        return r

    def to_wire(self, value: Any) -> Any:
        return self.array.to_wire(value)

    def from_wire(self, obj: Any, path: str) -> Any:
        return self.array.from_wire(obj, path)


@dataclass(frozen=True)
class StampList(Spec):
    """A list of [id, stamp_ns] pairs (or [`key`, `what`] pairs), stored as a tuple of tuples."""

    max_len: int = MAX_LIST_LEN
    key: Spec = SOURCE
    what: str = "stamp_ns"

    def check(self, value: Any, path: str) -> tuple[tuple[str, int], ...]:
        pair = f"[id, {self.what}]"
        if not isinstance(value, list | tuple):
            raise ValueError(f"{path}: expected list of {pair}, got {_tname(value)}")
        if len(value) > self.max_len:
            raise ValueError(f"{path}: more than {self.max_len} entries")
        out = []
        for i, item in enumerate(value):
            if not isinstance(item, list | tuple) or len(item) != 2:
                raise ValueError(f"{path}[{i}]: expected {pair}")
            k, t = item
            if type(k) is not str or type(t) is not int or not 0 <= t <= MAX_INT:
                k = self.key.check(k, f"{path}[{i}][0]")  # raises naming the entry, or
                t = _INT.check(t, f"{path}[{i}][1]")  # converts an int-like value
            elif self.key is not SOURCE or not SOURCE_RE.fullmatch(k):
                k = self.key.check(k, f"{path}[{i}][0]")
            out.append((k, t))
        return tuple(out)

    def to_wire(self, value: Any) -> Any:
        return [[s, t] for s, t in value]


@dataclass(frozen=True)
class StrMap(Spec):
    """A map str -> str (or str -> float|str when `numbers` is set), stored read-only."""

    numbers: bool = False

    def check(self, value: Any, path: str) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise ValueError(f"{path}: expected map, got {_tname(value)}")
        if len(value) > MAX_MAP_LEN:
            raise ValueError(f"{path}: more than {MAX_MAP_LEN} entries")
        out: dict[str, Any] = {}
        for k, v in value.items():
            key = _MAP_KEY.check(k, f"{path} key")
            if isinstance(v, str):
                out[key] = _MAP_STR.check(v, f"{path}[{key!r}]")
            elif self.numbers:
                out[key] = _FLOAT.check(v, f"{path}[{key!r}]")
            else:
                raise ValueError(f"{path}[{key!r}]: expected str, got {_tname(v)}")
        return types.MappingProxyType(out)

    def to_wire(self, value: Any) -> Any:
        return dict(value)


@dataclass(frozen=True)
class Nested(Spec):
    """A list of nested records, each one of `classes`, told apart by `kind` if several."""

    classes: tuple[type[Record], ...]
    max_len: int = MAX_LIST_LEN
    min_len: int = 0

    def _names(self) -> str:
        return " | ".join(c.__name__ for c in self.classes)

    def check(self, value: Any, path: str) -> tuple[Record, ...]:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{path}: expected list of {self._names()}, got {_tname(value)}")
        if not self.min_len <= len(value) <= self.max_len:
            raise ValueError(f"{path}: length {len(value)} not in [{self.min_len}, {self.max_len}]")
        for i, item in enumerate(value):
            if not isinstance(item, self.classes):
                raise ValueError(f"{path}[{i}]: expected {self._names()}, got {_tname(item)}")
        return tuple(value)

    def to_wire(self, value: Any) -> Any:
        return [item._to_wire() for item in value]

    def from_wire(self, obj: Any, path: str) -> Any:
        if not isinstance(obj, list):
            raise ValueError(f"{path}: expected list of {self._names()}, got {_tname(obj)}")
        if len(obj) > self.max_len:
            raise ValueError(f"{path}: more than {self.max_len} entries")
        out = []
        by_kind = {c.KIND: c for c in self.classes}
        for i, item in enumerate(obj):
            p = f"{path}[{i}]"
            cls = self.classes[0]
            if not isinstance(item, dict):
                raise ValueError(f"{p}: expected map, got {_tname(item)}")
            if len(self.classes) > 1:
                kind = item.get("kind")
                if not isinstance(kind, str) or kind not in by_kind:
                    raise ValueError(f"{p}.kind: expected one of {', '.join(by_kind)}")
                cls = by_kind[kind]
            out.append(cls._from_wire(item, p))
        return out


@dataclass(frozen=True)
class NestedOne(Spec):
    """One nested record of one of `classes` (told apart by `kind`), or None if `optional`."""

    classes: tuple[type[Record], ...]
    optional: bool = True

    def _names(self) -> str:
        return " | ".join(c.__name__ for c in self.classes)

    def check(self, value: Any, path: str) -> Record | None:
        if value is None and self.optional:
            return None
        if not isinstance(value, self.classes):
            raise ValueError(f"{path}: expected {self._names()}, got {_tname(value)}")
        return value

    def to_wire(self, value: Any) -> Any:
        return None if value is None else value._to_wire()

    def from_wire(self, obj: Any, path: str) -> Any:
        if obj is None and self.optional:
            return None
        if not isinstance(obj, dict):
            raise ValueError(f"{path}: expected map ({self._names()}), got {_tname(obj)}")
        by_kind = {c.KIND: c for c in self.classes}
        kind = obj.get("kind")
        if not isinstance(kind, str) or kind not in by_kind:
            raise ValueError(f"{path}.kind: expected one of {', '.join(by_kind)}")
        return by_kind[kind]._from_wire(obj, path)


def _spec(s: Spec) -> dict[str, Spec]:
    """Field metadata: the field is validated and converted by `s`."""
    return {"spec": s}


# --------------------------------------------------------------------------- records

R = TypeVar("R", bound="Record")

# per record class: its fields as (name, spec), and the names a wire map may carry
_FIELDS: dict[type, tuple[tuple[tuple[str, Spec], ...], frozenset[str]]] = {}


def _fields_of(cls: type) -> tuple[tuple[tuple[str, Spec], ...], frozenset[str]]:
    hit = _FIELDS.get(cls)
    if hit is None:
        flds = tuple((f.name, f.metadata["spec"]) for f in dataclasses.fields(cls))
        kind: set[str] = {"kind"} if getattr(cls, "KIND", "") else set()
        hit = (flds, frozenset({n for n, _ in flds} | kind))
        _FIELDS[cls] = hit
    return hit


_PATHS: dict[type, tuple[tuple[str, Spec, str], ...]] = {}


def _paths_of(cls: type) -> tuple[tuple[str, Spec, str], ...]:
    """(name, spec, "Class.name") of each field: a record's field paths in its errors."""
    hit = _PATHS.get(cls)
    if hit is None:
        hit = tuple((n, s, f"{cls.__name__}.{n}") for n, s in _fields_of(cls)[0])
        _PATHS[cls] = hit
    return hit


class Record:
    """Base of messages and nested records: validation, equality and wire conversion."""

    KIND: ClassVar[str] = ""  # the wire `kind` of a nested record, if it has one

    def __post_init__(self) -> None:
        cls = type(self)
        for name, spec, where in _paths_of(cls):
            object.__setattr__(self, name, spec.check(getattr(self, name), where))
        self._check_invariants(cls.__name__)

    def _check_invariants(self, path: str) -> None:
        """Cross-field checks; raise ValueError naming `path.field`."""

    def _to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.KIND} if self.KIND else {}
        for name, spec in _fields_of(type(self))[0]:
            out[name] = spec.to_wire(getattr(self, name))
        return out

    @classmethod
    def _from_wire(cls: type[R], obj: Any, path: str) -> R:
        if not isinstance(obj, dict):
            raise ValueError(f"{path}: expected map, got {_tname(obj)}")
        flds, names = _fields_of(cls)
        if len(obj) != len(names) or not names.issuperset(obj):
            for name, _ in flds:
                if name not in obj:
                    raise ValueError(f"{path}.{name}: missing field")
            extra = sorted(str(k) for k in obj if k not in names)
            if extra:
                raise ValueError(f"{path}.{extra[0]}: unexpected field")
        msg = object.__new__(cls)
        for name, spec in flds:
            where = f"{path}.{name}"
            value = spec.check_decoded(spec.from_wire(obj[name], where), where)
            object.__setattr__(msg, name, value)
        msg._check_invariants(path)
        return msg

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or not np.array_equal(a, b, equal_nan=True):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


spec = _spec  # field metadata for records defined in other modules
tname = _tname
short = _short
