"""The plain state format of checkpoints: nothing in a file the tool reads back can run code.

A checkpoint (``track``'s ``checkpoint.pt``, ``refine``'s) is written with ``torch.save`` and read with
``torch.load(weights_only=True)`` and no extra allowed globals, so the file can hold only tensors, numbers, strings,
bytes and lists, tuples and dicts of them: PyTorch's restricted unpickler refuses anything else before it is built.
The tracker's objects are turned into that form here and back:

- an instance of one of the state classes the caller names (a :func:`class_table`: for a tracking run's checkpoint,
  :data:`rrto_slam.checkpoint.STATE_CLASSES`: the config sections, frame records, the maps, the local model, the
  smoother, the depth sources, ...) becomes ``{"__type__": NAME, "state": ...}``
  with its attributes (or its ``__getstate__``), and is rebuilt with ``cls.__new__`` and its ``__setstate__`` or
  attribute dict: no constructor, no other class, is ever named by the file;
- a NumPy array or scalar becomes its dtype, shape and bytes (numeric dtypes only); a NumPy ``Generator`` its
  PCG64 state; a ``torch.Generator`` its state tensor; a set a list;
- an object met twice is stored once and referenced (``{"__type__": "ref"}``), so shared objects (a parameter
  tensor and its optimiser's state key, a config section) stay shared.

Adding state to a checkpoint means adding its class to that table; encoding a class outside it is a programming
error and raises ``TypeError``.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from rrto_slam.errors import InputError
from rrto_slam.file_interface import atomic_write

TYPE = "__type__"
_NUMERIC_KINDS = "biufc"


def class_table(*classes: type) -> dict[str, type]:
    """The state classes a kind of checkpoint may hold, by qualified name (what :func:`encode` writes)."""
    return {f"{c.__module__}.{c.__qualname__}": c for c in classes}


# -- encoding -------------------------------------------------------------------------------------------------------
def encode(obj, classes: dict[str, type]):
    """``obj`` in the plain form (tensors, numbers, strings, bytes, lists, tuples, dicts); ``classes``: the state
    classes it may hold (:func:`class_table`)."""
    return _Encoder(classes).encode(obj)


class _Encoder:
    def __init__(self, classes: dict[str, type]):
        self.classes = classes
        self.seen: dict[int, int] = {}
        self.keep: list = []  # the objects ``seen`` refers to, alive until the end (their ids stay unique)

    def encode(self, obj):
        if isinstance(obj, np.generic):  # before the numbers: np.float64 is a float
            return self._array(np.asarray(obj), "scalar")
        if obj is None or isinstance(obj, (bool, int, float, str, bytes, torch.Tensor, torch.dtype, torch.device)):
            return obj
        if isinstance(obj, list):
            return [self.encode(v) for v in obj]
        if isinstance(obj, tuple):
            return tuple(self.encode(v) for v in obj)
        if isinstance(obj, dict):
            if TYPE in obj:
                raise TypeError(f"a dict with a {TYPE!r} key cannot be stored in a checkpoint")
            return {self.encode(k): self.encode(v) for k, v in obj.items()}
        if isinstance(obj, (set, frozenset)):
            return {TYPE: "set", "items": [self.encode(v) for v in sorted(obj)]}
        if isinstance(obj, Path):
            return {TYPE: "path", "path": str(obj)}
        if id(obj) in self.seen:
            return {TYPE: "ref", "id": self.seen[id(obj)]}
        ref = self.seen[id(obj)] = len(self.seen)
        self.keep.append(obj)
        if isinstance(obj, np.ndarray):
            out = self._array(obj, "ndarray")
        elif isinstance(obj, np.random.Generator):
            out = {TYPE: "numpy.Generator", "state": self.encode(obj.bit_generator.state)}
        elif isinstance(obj, torch.Generator):
            out = {TYPE: "torch.Generator", "device": str(obj.device), "state": obj.get_state()}
        else:
            name = f"{type(obj).__module__}.{type(obj).__qualname__}"
            if self.classes.get(name) is not type(obj):
                raise TypeError(f"{name} is not a state class of this checkpoint (its class_table)")
            raw = obj.__getstate__() if _own_getstate(type(obj)) else dict(vars(obj))
            out = {TYPE: name, "state": self.encode(raw)}
        out["id"] = ref
        return out

    @staticmethod
    def _array(a: np.ndarray, kind: str) -> dict:
        if a.dtype.kind not in _NUMERIC_KINDS:
            raise TypeError(f"a NumPy array of dtype {a.dtype} cannot be stored in a checkpoint")
        return {TYPE: kind, "dtype": a.dtype.str, "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def _own_getstate(cls: type) -> bool:
    return "__getstate__" in vars(cls) or any("__getstate__" in vars(b) for b in cls.__mro__[1:-1])


# -- decoding -------------------------------------------------------------------------------------------------------
class StateError(ValueError):
    """The plain data is not a state this version wrote."""


def decode(data, classes: dict[str, type]):
    """The objects :func:`encode` turned into ``data``, building only ``classes``; raises :class:`StateError` on
    anything else."""
    return _Decoder(classes).decode(data)


class _Decoder:
    def __init__(self, classes: dict[str, type]):
        self.classes = classes
        self.objects: dict[int, object] = {}

    def decode(self, data):
        if data is None or isinstance(data, (bool, int, float, str, bytes, torch.Tensor, torch.dtype, torch.device)):
            return data
        if isinstance(data, list):
            return [self.decode(v) for v in data]
        if isinstance(data, tuple):
            return tuple(self.decode(v) for v in data)
        if not isinstance(data, dict):
            raise StateError(f"unexpected {type(data).__name__}")
        kind = data.get(TYPE)
        if kind is None:
            return {self.decode(k): self.decode(v) for k, v in data.items()}
        if kind == "set":
            return set(self.decode(data["items"]))
        if kind == "path":
            return Path(_typed(data, "path", str))
        if kind == "ref":
            ref = data.get("id")
            if ref not in self.objects:
                raise StateError(f"a reference to object {ref!r}, which comes nowhere before it")
            return self.objects[ref]
        if kind == "scalar":
            return self._array(data)[()]
        ref = data.get("id")
        if not isinstance(ref, int) or ref in self.objects:
            raise StateError("an object without a valid id")
        if kind == "ndarray":
            obj = self.objects[ref] = self._array(data)
            return obj
        if kind == "numpy.Generator":
            state = self.decode(data.get("state"))
            if not isinstance(state, dict) or state.get("bit_generator") != "PCG64":
                raise StateError("a NumPy generator other than PCG64")
            bits = np.random.PCG64()
            bits.state = state
            obj = self.objects[ref] = np.random.Generator(bits)
            return obj
        if kind == "torch.Generator":
            obj = torch.Generator(_typed(data, "device", str))
            obj.set_state(_typed(data, "state", torch.Tensor))
            self.objects[ref] = obj
            return obj
        cls = self.classes.get(kind) if isinstance(kind, str) else None
        if cls is None:
            raise StateError(f"an object of type {kind!r}, which no checkpoint holds")
        obj = self.objects[ref] = cls.__new__(cls)
        state = self.decode(data.get("state"))
        if hasattr(cls, "__setstate__") and _own_getstate(cls):
            obj.__setstate__(state)
        elif isinstance(state, dict) and all(isinstance(k, str) for k in state):
            obj.__dict__.update(state)
        else:
            raise StateError(f"{kind}: its state is not a mapping of attribute names")
        return obj

    @staticmethod
    def _array(data: dict) -> np.ndarray:
        try:
            dtype = np.dtype(_typed(data, "dtype", str))
            shape = tuple(int(n) for n in _typed(data, "shape", list))
            if dtype.kind not in _NUMERIC_KINDS:
                raise StateError(f"an array of dtype {dtype}")
            return np.frombuffer(_typed(data, "data", bytes), dtype=dtype).reshape(shape).copy()
        except (TypeError, ValueError) as exc:
            raise StateError(f"a malformed array ({exc})") from None


def _typed(data: dict, key: str, kind: type):
    value = data.get(key)
    if not isinstance(value, kind):
        raise StateError(f"{key!r} is not a {kind.__name__}")
    return value


# -- files ----------------------------------------------------------------------------------------------------------
def save_state(path: Path, state: dict) -> None:
    """``state`` (plain form) to ``path``, atomically. Serialised in memory first, so that a full disk is an
    ``OSError`` of the write (a :class:`~rrto_slam.errors.DiskFullError` naming the file), not a PyTorch error."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    with atomic_write(path, "wb") as f:
        f.write(buffer.getbuffer())


def load_state(path: Path) -> dict:
    """The plain data in ``path``, read with ``weights_only=True``; :class:`InputError` in one line for a file that
    is unreadable or holds anything but plain data (a pickle planted to run code is refused before it is built)."""
    try:
        # a run tracked on a GPU resumes there; without one its tensors load to the host
        data = torch.load(path, weights_only=True, map_location=None if torch.cuda.is_available() else "cpu")
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is the same problem for the user
        if isinstance(exc, OSError) and not isinstance(exc, EOFError):
            raise InputError(f"{path}: cannot read the checkpoint ({exc.strerror or exc})") from None
        reason = _first_line(exc)
        if "Weights only load failed" in str(exc) or "Unsupported global" in str(exc):
            reason = "it holds objects other than plain data, which an rrto-slam checkpoint never does"
        raise InputError(f"{path}: not an rrto-slam checkpoint ({reason}); nothing in it was run") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: not an rrto-slam checkpoint")
    return data


def _first_line(exc: BaseException) -> str:
    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__
