"""A pickle reader that an untrusted file cannot steer into running code or corrupting memory.

`load_pickle(path)` reads a dataset pickle in three steps:

1. **Scan** (`scan_pickle`): the opcode stream is walked with `pickletools.genops` and its stack
   simulated *before anything is built*. Refused: opcodes no dataset pickle needs (persistent
   ids, extension codes, `INST` / `OBJ` / `NEWOBJ`, out-of-band buffers), any global outside the
   allow-list, nesting deeper than `MAX_DEPTH` (a 200,000-deep tuple used as a dict key crashes
   CPython's recursive hash), a container modified after it was put inside another one (which
   is how self-referencing structures are written), and an expanded size beyond
   `memory_limit(file size)` (memo references count once per use, so a few bytes of shared
   references cannot stand for gigabytes).
2. **Unpickle** with globals that are not NumPy's functions but strict stand-ins:
   `numpy.dtype` yields a `_DtypeSpec` that accepts only a builtin numeric, bool, bytes or
   unicode type and a `BUILD` state equal to that type's own (a state that clears or sets flags,
   the memory-corruption attack, is refused); `scalar`, `_reconstruct` / `BUILD` and
   `_frombuffer` rebuild values with `np.frombuffer` from a byte string whose length must match
   the declared shape exactly. Object, structured, subarray and void dtypes never exist.
   `bytearray` accepts only bytes (never a size), `_codecs.encode` only latin-1 text.
3. **Finish**: array stand-ins are replaced by plain `np.ndarray`s (each shared object once).

Every refusal is a `DataError` naming the file and the reason.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import pickletools
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.errors import DataError

MAX_DEPTH = 48
"""Deepest nesting a dataset pickle may have (the official files need about 10)."""

MEMORY_FLOOR = 256 << 20
"""Bytes any pickle may expand to, whatever its size (see `memory_limit`)."""

MAX_STACK = 1_000_000
"""Most values on the unpickler's stack at once (honest pickles batch 1000 items a container)."""

_ALLOWED_KINDS = "biufcSU"
"""NumPy dtype kinds that may be rebuilt: bool, integers, floats, complex, bytes, unicode."""

_MAX_ITEMSIZE = 1 << 16

_REFUSED_OPCODES = frozenset(
    {
        "PERSID",
        "BINPERSID",
        "EXT1",
        "EXT2",
        "EXT4",
        "INST",
        "OBJ",
        "NEWOBJ",
        "NEWOBJ_EX",
        "NEXT_BUFFER",
        "READONLY_BUFFER",
    }
)


def memory_limit(file_size: int) -> int:
    """The most bytes a pickle of `file_size` bytes may expand to: `MEMORY_FLOOR` plus 16x
    its size (an honest pickle expands to about its own size)."""
    return MEMORY_FLOOR + 16 * int(file_size)


class PickleRefused(Exception):
    """Raised inside the reader; `load_pickle` turns it into a `DataError` naming the file."""


# --- step 1: the opcode scan ---------------------------------------------------------------------


class _Node:
    """A simulated stack value: how deep it nests, how many bytes it expands to, and whether it
    already sits inside another value (then it may no longer change)."""

    __slots__ = ("depth", "weight", "frozen", "is_global", "made_by", "text")

    def __init__(self, depth: int = 0, weight: int = 16, is_global: str | None = None) -> None:
        self.depth, self.weight, self.frozen, self.is_global = depth, weight, False, is_global
        self.made_by: str | None = None  # the global a REDUCE called to make this value
        self.text: str | None = None  # for string constants (STACK_GLOBAL's operands)


_MARK = object()


class _Scanner:
    """Simulates the unpickler's stack over `pickletools.genops` (see `scan_pickle`)."""

    def __init__(self, limit: int, strict: bool = True, max_memo: int = 1_000_000) -> None:
        self.limit, self.strict, self.max_memo = limit, strict, max_memo
        self.stack: list[Any] = []
        self.memo: dict[int, _Node] = {}

    def pop(self) -> _Node:
        if not self.stack or self.stack[-1] is _MARK:
            raise PickleRefused("not a readable pickle (malformed opcode stream: stack underflow)")
        return self.stack.pop()

    def pop_mark(self) -> list[_Node]:
        items: list[_Node] = []
        while self.stack and self.stack[-1] is not _MARK:
            items.append(self.stack.pop())
        if not self.stack:
            raise PickleRefused("not a readable pickle (malformed opcode stream: no mark)")
        self.stack.pop()
        items.reverse()
        return items

    def push(self, node: _Node) -> None:
        if node.depth > MAX_DEPTH:
            raise PickleRefused(f"nesting deeper than {MAX_DEPTH} levels")
        if node.weight > self.limit:
            raise PickleRefused(
                f"it would expand to more than {self.limit >> 20} MiB in memory "
                f"(the bound for a file of this size)"
            )
        if len(self.stack) >= MAX_STACK:
            raise PickleRefused(f"more than {MAX_STACK} values on the stack at once")
        self.stack.append(node)

    def combine(self, children: list[_Node], base: int = 56) -> _Node:
        for child in children:
            child.frozen = True
        depth = 1 + max((c.depth for c in children), default=0)
        weight = base + sum(8 + c.weight for c in children)
        return _Node(depth, min(weight, self.limit + 1))

    def extend(self, container: _Node, children: list[_Node]) -> None:
        if container.frozen or container in children:
            raise PickleRefused("a container changes after it was stored (self-reference)")
        grown = self.combine(children, base=container.weight)
        container.depth = max(container.depth, grown.depth)
        container.weight = grown.weight
        self.push(container)

    def step(self, name: str, arg: Any) -> None:
        if name in _REFUSED_OPCODES:
            if self.strict:
                raise PickleRefused(f"opcode {name} is not allowed in a dataset pickle")
            _STRUCTURE_ONLY[name](self, arg)
            return
        handler = _HANDLERS.get(name)
        if handler is not None:
            handler(self, arg)
        elif name in _EMPTY_CONTAINERS:
            self.push(_Node(1, 56))
        else:  # a constant: numbers, strings, bytes, None, booleans
            size = len(arg) if isinstance(arg, (bytes, bytearray, str)) else 16
            self.push(_Node(0, 40 + size))


def _op_mark(s: _Scanner, arg: Any) -> None:
    s.stack.append(_MARK)


def _op_from_mark(s: _Scanner, arg: Any) -> None:
    s.push(s.combine(s.pop_mark()))


def _op_tuple(n: int):
    def handler(s: _Scanner, arg: Any) -> None:
        s.push(s.combine([s.pop() for _ in range(n)][::-1]))

    return handler


def _op_append(s: _Scanner, arg: Any) -> None:
    item = s.pop()
    s.extend(s.pop(), [item])


def _op_setitem(s: _Scanner, arg: Any) -> None:
    value, key = s.pop(), s.pop()
    s.extend(s.pop(), [key, value])


def _op_extend_from_mark(s: _Scanner, arg: Any) -> None:
    items = s.pop_mark()
    s.extend(s.pop(), items)


def _op_build(s: _Scanner, arg: Any) -> None:
    state, target = s.pop(), s.pop()
    made_by = target.made_by or ""
    if s.strict and not made_by.endswith((".dtype", "._reconstruct")):
        raise PickleRefused("BUILD on something other than a numpy array or dtype")
    target.made_by = "built"  # a second BUILD on the same value is refused
    s.extend(target, [state])


def _op_reduce(s: _Scanner, arg: Any) -> None:
    args, func = s.pop(), s.pop()
    if func.is_global is None and s.strict:
        raise PickleRefused("REDUCE calls something that is not an allowed global")
    node = s.combine([args])
    node.depth, node.made_by = args.depth, func.is_global
    s.push(node)


def _op_global(s: _Scanner, arg: Any) -> None:
    module, _, name = str(arg).partition(" ")
    s.push(_Node(0, 16, is_global=_check_global(module, name) if s.strict else str(arg)))


def _op_stack_global(s: _Scanner, arg: Any) -> None:
    name, module = s.pop(), s.pop()
    if name.is_global is not None or module.is_global is not None:
        raise PickleRefused("not a readable pickle (malformed STACK_GLOBAL)")
    if name.text is None or module.text is None:
        raise PickleRefused("STACK_GLOBAL names must be constant strings")
    found = _check_global(module.text, name.text) if s.strict else f"{module.text}.{name.text}"
    s.push(_Node(0, 16, is_global=found))


def _op_put(s: _Scanner, arg: Any) -> None:
    if not s.stack or s.stack[-1] is _MARK:
        raise PickleRefused("not a readable pickle (malformed opcode stream: PUT of nothing)")
    s.memo[int(arg) if arg is not None else len(s.memo)] = s.stack[-1]
    if len(s.memo) > s.max_memo:
        raise PickleRefused(f"more than {s.max_memo} memoised values for a file of this size")


def _op_get(s: _Scanner, arg: Any) -> None:
    node = s.memo.get(int(arg))
    if node is None:
        raise PickleRefused(f"not a readable pickle (malformed opcode stream: memo {arg} is unset)")
    s.push(node)


def _op_pop(s: _Scanner, arg: Any) -> None:
    if s.stack and s.stack[-1] is _MARK:
        s.stack.pop()
    else:
        s.pop()


def _op_pop_mark(s: _Scanner, arg: Any) -> None:
    s.pop_mark()


def _op_dup(s: _Scanner, arg: Any) -> None:
    node = s.pop()
    s.push(node)
    s.push(node)


def _op_nothing(s: _Scanner, arg: Any) -> None:
    pass


def _op_unicode(s: _Scanner, arg: Any) -> None:
    node = _Node(0, 40 + len(arg))
    node.text = arg
    s.push(node)


def _op_pop_push(n: int):
    def handler(s: _Scanner, arg: Any) -> None:
        s.push(s.combine([s.pop() for _ in range(n)][::-1]))

    return handler


_STRUCTURE_ONLY = {  # the refused opcodes' stack effects, for `scan_pickle(strict=False)`
    "PERSID": lambda s, arg: s.push(_Node(0, 16)),
    "BINPERSID": _op_pop_push(1),
    "EXT1": lambda s, arg: s.push(_Node(0, 16)),
    "EXT2": lambda s, arg: s.push(_Node(0, 16)),
    "EXT4": lambda s, arg: s.push(_Node(0, 16)),
    "INST": _op_from_mark,
    "OBJ": _op_from_mark,
    "NEWOBJ": _op_pop_push(2),
    "NEWOBJ_EX": _op_pop_push(3),
    "NEXT_BUFFER": lambda s, arg: s.push(_Node(0, 16)),
    "READONLY_BUFFER": _op_nothing,
}

_EMPTY_CONTAINERS = frozenset({"EMPTY_LIST", "EMPTY_DICT", "EMPTY_TUPLE", "EMPTY_SET"})

_HANDLERS = {
    "MARK": _op_mark,
    "TUPLE": _op_from_mark,
    "LIST": _op_from_mark,
    "DICT": _op_from_mark,
    "FROZENSET": _op_from_mark,
    "TUPLE1": _op_tuple(1),
    "TUPLE2": _op_tuple(2),
    "TUPLE3": _op_tuple(3),
    "APPEND": _op_append,
    "APPENDS": _op_extend_from_mark,
    "SETITEM": _op_setitem,
    "SETITEMS": _op_extend_from_mark,
    "ADDITEMS": _op_extend_from_mark,
    "BUILD": _op_build,
    "REDUCE": _op_reduce,
    "GLOBAL": _op_global,
    "STACK_GLOBAL": _op_stack_global,
    "PUT": _op_put,
    "BINPUT": _op_put,
    "LONG_BINPUT": _op_put,
    "MEMOIZE": _op_put,
    "GET": _op_get,
    "BINGET": _op_get,
    "LONG_BINGET": _op_get,
    "POP": _op_pop,
    "POP_MARK": _op_pop_mark,
    "DUP": _op_dup,
    "PROTO": _op_nothing,
    "FRAME": _op_nothing,
    "STOP": _op_nothing,
    "UNICODE": _op_unicode,
    "BINUNICODE": _op_unicode,
    "SHORT_BINUNICODE": _op_unicode,
    "BINUNICODE8": _op_unicode,
}


def scan_pickle(stream: io.BufferedIOBase, file_size: int, strict: bool = True) -> None:
    """Walk the opcodes of one pickle in `stream` (up to its STOP) and refuse what a dataset
    pickle never needs.

    Args:
        file_size: sets the memory bound (`memory_limit`).
        strict: the dataset rules (allow-listed globals and opcodes only). False checks only the
            structure (depth, self-references, expanded size) and leaves the globals to another
            unpickler's allow-list, e.g. torch's `weights_only` loader for checkpoints.

    Raises:
        PickleRefused: the reason (see the module docstring).
    """
    scanner = _Scanner(memory_limit(file_size), strict, max_memo=1_000_000 + file_size // 256)
    try:
        for opcode, arg, _pos in pickletools.genops(stream):
            scanner.step(opcode.name, arg)
    except PickleRefused:
        raise
    except (ValueError, TypeError) as exc:  # genops: truncated stream, unknown opcode
        raise PickleRefused(f"not a readable pickle ({_short(exc)})") from None
    if len(scanner.stack) != 1 or scanner.stack[0] is _MARK:
        raise PickleRefused(
            "not a readable pickle (malformed opcode stream: does not end with one value)"
        )


# --- step 2: the stand-in globals ----------------------------------------------------------------


class _NdarrayMarker:
    """What `numpy.ndarray` resolves to: only an argument of `_reconstruct`, never called."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise PickleRefused("numpy.ndarray may only be rebuilt through _reconstruct")


class _DtypeSpec:
    """What `numpy.dtype(name, align, copy)` resolves to: a builtin dtype, checked.

    `BUILD` must pass exactly the state NumPy itself writes for that dtype; the real
    `np.dtype.__setstate__` is never called.
    """

    __hash__ = None  # type: ignore[assignment]

    def __init__(self, name: Any = None, align: Any = False, copy: Any = True, *extra: Any) -> None:
        if extra or not isinstance(name, str) or len(name) > 16:
            raise PickleRefused("numpy.dtype with unexpected arguments")
        try:
            dtype = np.dtype(name)
        except TypeError:
            raise PickleRefused(f"unknown numpy dtype {name[:16]!r}") from None
        _check_dtype(dtype)
        self.dtype: np.dtype = dtype
        self.built = False

    def __setstate__(self, state: Any) -> None:
        if self.built or not isinstance(state, tuple) or len(state) not in (8, 9):
            raise PickleRefused("a numpy dtype with a tampered state")
        order = state[1]
        if order not in ("<", ">", "|", "="):
            raise PickleRefused("a numpy dtype with a tampered state")
        dtype = self.dtype.newbyteorder(order) if order in "<>" else self.dtype
        if dtype.kind in "SU" and isinstance(state[5], int) and state[5] > 0:
            if state[5] > _MAX_ITEMSIZE:
                raise PickleRefused("a numpy string dtype wider than 64 KiB")
            dtype = np.dtype((dtype.type, state[5] // (4 if dtype.kind == "U" else 1)))
            dtype = dtype.newbyteorder(order) if order in "<>" else dtype
        if tuple(state) != dtype.__reduce__()[2]:
            raise PickleRefused(
                f"a numpy dtype {self.dtype.str} whose pickled state is not its own (flags or "
                f"fields changed)"
            )
        self.dtype, self.built = dtype, True


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise PickleRefused(
            f"numpy dtype {dtype} is not allowed (only plain numbers, bools and strings)"
        )
    if dtype.itemsize > _MAX_ITEMSIZE:
        raise PickleRefused("a numpy dtype wider than 64 KiB")


def _real_dtype(spec: Any) -> np.dtype:
    if not isinstance(spec, _DtypeSpec):
        raise PickleRefused("a numpy value without a plain dtype")
    _check_dtype(spec.dtype)
    return spec.dtype


def _byte_string(data: Any) -> bytes | bytearray:
    if not isinstance(data, (bytes, bytearray)):
        raise PickleRefused("numpy data that is not a byte string")
    return data


def _from_bytes(data: Any, dtype: np.dtype, shape: tuple[int, ...], order: str) -> np.ndarray:
    """An array of `shape` from exactly the bytes it needs (never more, never fewer)."""
    data = _byte_string(data)
    if not isinstance(shape, tuple) or not all(
        isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 1 << 40 for d in shape
    ):
        raise PickleRefused("a numpy array with an invalid shape")
    if len(shape) > 32:
        raise PickleRefused("a numpy array with more than 32 axes")
    count = 1
    for d in shape:
        count *= d
    if count * dtype.itemsize != len(data):
        raise PickleRefused(
            f"a numpy array of shape {shape} {dtype} needs {count * dtype.itemsize} bytes, "
            f"the file gives {len(data)}"
        )
    if order not in ("C", "F"):
        raise PickleRefused("a numpy array with an invalid memory order")
    return np.frombuffer(data, dtype=dtype).reshape(shape, order=order)


def _scalar(spec: Any, data: Any = None) -> Any:
    dtype = _real_dtype(spec)
    return _from_bytes(data, dtype, (), "C")[()].copy()


class _ArraySpec:
    """What `_reconstruct(ndarray, (0,), b'b')` resolves to; `BUILD` supplies the array."""

    __hash__ = None  # type: ignore[assignment]

    def __init__(self) -> None:
        self.array: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        if self.array is not None or not isinstance(state, tuple):
            raise PickleRefused("a numpy array with an invalid state")
        if len(state) == 5:
            state = state[1:]  # (version, shape, dtype, is_fortran, rawdata)
        if len(state) != 4:
            raise PickleRefused("a numpy array with an invalid state")
        shape, spec, fortran, raw = state
        if not isinstance(fortran, bool):
            raise PickleRefused("a numpy array with an invalid state")
        self.array = _from_bytes(raw, _real_dtype(spec), shape, "F" if fortran else "C")


def _reconstruct(cls: Any, shape: Any = None, typecode: Any = None) -> _ArraySpec:
    if cls is not _NdarrayMarker or shape != (0,) or typecode not in (b"b", "b"):
        raise PickleRefused("numpy _reconstruct with unexpected arguments")
    return _ArraySpec()


def _frombuffer(buf: Any, spec: Any, shape: Any, order: Any) -> np.ndarray:
    return _from_bytes(buf, _real_dtype(spec), shape, order)


def _bytearray(data: Any = b"", encoding: Any = None) -> bytearray:
    if isinstance(data, str) and encoding in ("latin1", "latin-1"):
        return bytearray(data.encode("latin-1"))
    if isinstance(data, (bytes, bytearray)) and encoding is None:
        return bytearray(data)
    raise PickleRefused("bytearray from anything but a byte string")


def _codecs_encode(text: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1") or errors != "strict":
        raise PickleRefused("_codecs.encode other than latin-1 text to bytes")
    return text.encode("latin-1")


def _empty_bytes(*args: Any) -> bytes:
    """`bytes()`: how protocols 0-2 write an empty byte string (any argument is refused)."""
    if args:
        raise PickleRefused("bytes() with arguments")
    return b""


def _complex(real: Any = 0.0, imag: Any = 0.0) -> complex:
    if not all(isinstance(x, (int, float)) for x in (real, imag)):
        raise PickleRefused("complex from anything but numbers")
    return complex(real, imag)


def _container(kind: type):
    def build(items: Any = ()) -> Any:
        if not isinstance(items, (list, tuple)):
            raise PickleRefused(f"{kind.__name__} from anything but a list")
        return kind(items)

    build.__name__ = kind.__name__
    return build


def _ordered_dict(items: Any = ()) -> collections.OrderedDict:
    if items not in ((), []):
        raise PickleRefused("OrderedDict with unexpected arguments")
    return collections.OrderedDict()


def _allowed_globals() -> dict[tuple[str, str], Any]:
    """(module, name) -> stand-in for every global a dataset pickle may reference."""
    table: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): _NdarrayMarker,
        ("numpy", "dtype"): _DtypeSpec,
        ("_codecs", "encode"): _codecs_encode,
        ("builtins", "set"): _container(set),
        ("builtins", "frozenset"): _container(frozenset),
        ("builtins", "bytearray"): _bytearray,
        ("builtins", "bytes"): _empty_bytes,
        ("builtins", "complex"): _complex,
        ("collections", "OrderedDict"): _ordered_dict,
    }
    # numpy 1.x pickles name numpy.core, numpy 2.x numpy._core; both get the same stand-ins.
    for core in ("numpy.core", "numpy._core"):
        for module in (f"{core}.multiarray", f"{core}._multiarray_umath"):
            table[(module, "_reconstruct")] = _reconstruct
            table[(module, "scalar")] = _scalar
        table[(f"{core}.numeric", "_frombuffer")] = _frombuffer
    return table


_TABLE = _allowed_globals()


def _normalise(module: str, name: str) -> tuple[str, str]:
    """Python 2 names (`__builtin__.set`, written by protocols 0-2) -> Python 3 names."""
    import _compat_pickle

    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


def _check_global(module: str, name: str) -> str:
    module, name = _normalise(module, name)
    if (module, name) not in _TABLE:
        raise PickleRefused(
            f"refuses to unpickle {module[:80]}.{name[:80]}: not allowed in a dataset pickle"
        )
    return f"{module}.{name}"


class _StandInUnpickler(pickle.Unpickler):
    """Resolves only the allow-listed globals, to the stand-ins above."""

    def find_class(self, module: str, name: str) -> Any:
        _check_global(module, name)
        return _TABLE[_normalise(module, name)]

    def persistent_load(self, pid: Any) -> Any:
        raise PickleRefused("persistent ids are not allowed in a dataset pickle")


# --- step 3: replace the stand-ins ---------------------------------------------------------------


def _finish(obj: Any, done: dict[int, Any]) -> Any:
    """`obj` with every `_ArraySpec` replaced by its array; each shared object visited once.
    Depth is bounded by the scan, so recursion is safe."""
    key = id(obj)
    if key in done:
        return done[key]
    if isinstance(obj, _ArraySpec):
        if obj.array is None:
            raise PickleRefused("a numpy array without its data")
        out: Any = obj.array
    elif isinstance(obj, _DtypeSpec):
        raise PickleRefused("a bare numpy dtype where data was expected")
    elif isinstance(obj, list):
        done[key] = obj
        obj[:] = [_finish(v, done) for v in obj]
        return obj
    elif isinstance(obj, dict):
        done[key] = obj
        for k in obj:
            obj[k] = _finish(obj[k], done)
        return obj
    elif isinstance(obj, tuple):
        out = tuple(_finish(v, done) for v in obj)
    else:
        out = obj
    done[key] = out
    return out


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 120 else text[:117] + "..."


def load_pickle(path: str | os.PathLike[str]) -> Any:
    """Read the dataset pickle `path` safely (see the module docstring).

    Raises:
        DataError: missing, not a regular file, not a pickle, truncated, or refused
            (`"<file>: refuses to unpickle os.system: not allowed in a dataset pickle"`).
    """
    from xpoint.io import require_regular_file

    path = Path(path)
    size = require_regular_file(path, "a .pkl file").st_size
    try:
        with open(path, "rb", buffering=1 << 20) as f:
            scan_pickle(f, size)
            f.seek(0)
            obj = _StandInUnpickler(f).load()
        return _finish(obj, {})
    except PickleRefused as exc:
        reason = str(exc)
        if not reason.startswith(("refuses", "not a readable")):
            reason = f"refused as unsafe: {reason}"
        raise DataError(f"{path}: {reason}") from None
    except MemoryError:
        raise DataError(f"{path}: refused: unpickling it ran out of memory") from None
    except Exception as exc:  # UnpicklingError, EOFError, ValueError, TypeError, ...
        raise DataError(
            f"{path}: not a readable pickle ({type(exc).__name__}: {_short(exc)})"
        ) from None
