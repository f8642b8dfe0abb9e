"""Read a ``torch.save``'d state dict of tensors into numpy arrays, without importing torch.

A service that runs a model (controller, adapter) needs only numpy; importing torch costs
~1.4 s, most of a hot swap. The format is torch's zip archive: ``<root>/data.pkl`` pickles
the dict, each tensor a call of ``torch._utils._rebuild_tensor_v2`` on a storage kept as
raw bytes in ``<root>/data/<key>`` (``<root>/byteorder`` says which byte order).

A weight file is untrusted input, and reading one is bounded (DESIGN.md, "Models"): it cannot
run code, read outside its own bytes, or make the reader allocate more than `Limits` allows.

- The archive: the file's size, the number of entries (counted from the end-of-central-directory
  record before zipfile builds an object per entry), each member's uncompressed size and the
  total, both as the zip declares them and as they are really read (every read is capped, so a
  header that lies about a size gains nothing); stored or deflated members only.
- The pickle: a closed list of opcodes, those a state dict needs (no lists, floats, object
  building, extension codes), run by the stdlib's pure-Python unpickler; globals only
  ``torch._utils._rebuild_tensor_v2``, ``collections.OrderedDict`` and the storage types of
  the dtypes below; ``REDUCE`` calls only those two; ``BUILD`` only sets a dict's metadata,
  which is dropped. Any other class or opcode is refused (as ``torch.load(weights_only=True)``
  refuses it).
- Each tensor: its storage's element count as the pickle declares it must be the member's
  real byte size; shape, strides and offset are checked against that size (strides >= 0,
  every element of the view inside its own storage) before an array is made.

Arrays come out with the shapes and strides that ``torch.load(...).numpy()`` gives them,
each over its own copy of the data. Every refusal is a :class:`PtFormatError` naming the
file, the tensor or member, and what was wrong.
"""
from __future__ import annotations

import collections
import io
import math
import pickle
import pickletools
import re
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
    "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}

MiB = 1 << 20


@dataclass(frozen=True)
class Limits:
    """What reading one weight file may cost. The defaults are far above the nets of this
    project (a few KB to a few MB) and far below what would hurt a 2-core robot computer."""

    file_bytes: int = 256 * MiB
    """The .pt file on disk."""
    entries: int = 4096
    """Members of the zip archive (torch writes ~6 plus one per storage)."""
    central_directory_bytes: int = 16 * MiB
    """The zip's table of contents, read whole by zipfile before any member."""
    member_bytes: int = 256 * MiB
    """One member, uncompressed."""
    total_bytes: int = 512 * MiB
    """Every member read plus every tensor copied, uncompressed."""
    pickle_bytes: int = 16 * MiB
    """``data.pkl``: names and shapes, kilobytes for a real state dict."""
    tensors: int = 4096
    """Entries of the state dict."""
    ndim: int = 16
    """Dimensions of one tensor."""
    elements: int = 1 << 28
    """Elements of one tensor (a stride-0 view may show more elements than it stores)."""
    stride: int = 1 << 40
    """One stride, in elements: beyond any real layout, small enough that byte strides cannot
    overflow."""


LIMITS = Limits()


class PtFormatError(ValueError):
    """A file that is not a torch state dict of plain tensors, or one that breaks a limit."""


# ---- the archive ---------------------------------------------------------------------------

_EOCD, _EOCD64_LOCATOR, _EOCD64 = b"PK\x05\x06", b"PK\x06\x07", b"PK\x06\x06"


def _central_directory(f, size: int, path: Path) -> tuple[int, int]:
    """(entries, central directory bytes) from the end-of-central-directory record, found
    where zipfile looks for it (a record at the very end, else the last one in the comment
    window), zip64 included."""
    tail_len = min(size, 22 + 0xFFFF + 20 + 56)
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    i = len(tail) - 22 if tail[-22:-18] == _EOCD and tail[-2:] == b"\0\0" else tail.rfind(_EOCD)
    if i < 0 or len(tail) - i < 22:
        raise PtFormatError(f"{path}: not a torch zip archive (no end of central directory)")
    entries, cd_bytes = struct.unpack("<HI", tail[i + 10:i + 16])
    if entries == 0xFFFF or cd_bytes == 0xFFFFFFFF:
        # zip64: the locator sits right before the record, the zip64 record right before it.
        j = i - 20
        if j < 56 or tail[j:j + 4] != _EOCD64_LOCATOR or tail[j - 56:j - 52] != _EOCD64:
            raise PtFormatError(f"{path}: not a torch zip archive (broken zip64 end of central directory)")
        entries, cd_bytes = struct.unpack("<QQ", tail[j - 56 + 32:j - 56 + 48])
    return entries, cd_bytes


class _Archive:
    """The members of one archive, read under the limits."""

    def __init__(self, f, size: int, path: Path, lim: Limits):
        self.path, self.lim = path, lim
        entries, cd_bytes = _central_directory(f, size, path)
        if entries > lim.entries:
            raise PtFormatError(f"{path}: {entries} entries in the archive, more than the limit of {lim.entries}")
        if cd_bytes > lim.central_directory_bytes:
            raise PtFormatError(f"{path}: central directory of {cd_bytes} bytes, more than the limit of "
                                f"{lim.central_directory_bytes}")
        f.seek(0)
        self.zip = zipfile.ZipFile(f)
        infos = self.zip.infolist()
        if len(infos) > lim.entries:
            raise PtFormatError(f"{path}: {len(infos)} entries in the archive, more than the limit of {lim.entries}")
        self.info = {i.filename: i for i in infos}
        big = max(infos, key=lambda i: i.file_size, default=None)
        if big is not None and big.file_size > lim.member_bytes:
            raise PtFormatError(f"{path}: member {big.filename} declares {big.file_size} bytes, more than the "
                                f"limit of {lim.member_bytes}")
        declared = sum(i.file_size for i in infos)
        if declared > lim.total_bytes:
            raise PtFormatError(f"{path}: the members declare {declared} bytes in all, more than the limit of "
                                f"{lim.total_bytes}")
        self.read_bytes = 0  # every member byte read and every tensor byte copied so far

    def charge(self, n: int, what: str) -> None:
        self.read_bytes += n
        if self.read_bytes > self.lim.total_bytes:
            raise PtFormatError(f"{self.path}: {what} takes the total past the limit of {self.lim.total_bytes} bytes")

    def read(self, name: str, cap: int) -> bytes:
        info = self.info.get(name)
        if info is None:
            raise PtFormatError(f"{self.path}: no member {name} in the archive")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            # bzip2 and lzma members decompress without an output bound in zipfile
            raise PtFormatError(f"{self.path}: member {name} uses compression {info.compress_type} "
                                "(only stored or deflated)")
        if info.file_size > cap:
            raise PtFormatError(f"{self.path}: member {name} declares {info.file_size} bytes, more than the "
                                f"limit of {cap}")
        self.charge(info.file_size, f"member {name}")
        with self.zip.open(info) as m:
            # The header may lie: never read more than it declares (which is within the limit),
            # whatever the compressed stream would inflate to.
            data = m.read(info.file_size + 1)
        if len(data) != info.file_size:
            raise PtFormatError(f"{self.path}: member {name} holds {len(data)} bytes, its header says "
                                f"{info.file_size}")
        return data


# ---- the pickle ----------------------------------------------------------------------------

@dataclass(frozen=True)
class _StorageType:
    name: str


@dataclass(frozen=True)
class _StorageRef:
    kind: str
    key: str
    numel: int


@dataclass(frozen=True)
class _TensorSpec:
    storage: object
    offset: object
    size: object
    stride: object


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    """Stands for torch's: records the call, checked once the tensor's name is known."""
    return _TensorSpec(storage, offset, size, stride)


_OPCODES = ("PROTO", "FRAME", "STOP", "MARK", "GLOBAL", "STACK_GLOBAL", "BINPUT", "LONG_BINPUT", "MEMOIZE",
            "BINGET", "LONG_BINGET", "EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3", "EMPTY_DICT",
            "SETITEM", "SETITEMS", "BININT", "BININT1", "BININT2", "LONG1", "NEWTRUE", "NEWFALSE", "NONE",
            "BINUNICODE", "SHORT_BINUNICODE", "BINPERSID", "REDUCE", "BUILD")
_OPCODE_NAMES = {op.code.encode("latin-1")[0]: op.name for op in pickletools.opcodes}
_KEY = re.compile(r"[0-9A-Za-z_]{1,64}\Z")


class _OpcodeRefused(Exception):
    pass


class _Dispatch(dict):
    def __missing__(self, code):
        raise _OpcodeRefused(_OPCODE_NAMES.get(code, f"0x{code:02x}"))


class _Unpickler(pickle._Unpickler):
    """The stdlib's pure-Python unpickler with every opcode outside `_OPCODES` removed."""

    dispatch = _Dispatch({code: fn for code, fn in pickle._Unpickler.dispatch.items()
                          if _OPCODE_NAMES.get(code) in _OPCODES})

    def __init__(self, data: bytes, path: Path):
        super().__init__(io.BytesIO(data))
        self.path = path
        self.kinds: dict[str, str] = {}  # storage key -> its storage type

    def load(self):
        try:
            return super().load()
        except _OpcodeRefused as e:
            raise PtFormatError(f"{self.path}: refusing pickle opcode {e} (a state dict of plain tensors needs "
                                "only dicts, tuples, ints, strings and tensor storages)") from None

    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor_v2
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if module == "torch" and name in _DTYPES:
            return _StorageType(name)
        if module == "torch" and name.endswith("Storage"):
            raise PtFormatError(f"{self.path}: refusing storage type torch.{name} (readable dtypes: "
                                f"{', '.join(sorted(_DTYPES))})")
        raise PtFormatError(f"{self.path}: refusing {module}.{name} in the pickle (a state dict of plain "
                            "tensors is expected)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)
                and isinstance(pid[2], str) and _KEY.match(pid[2]) and type(pid[4]) is int and pid[4] >= 0):
            raise PtFormatError(f"{self.path}: unexpected persistent id {_short(pid)}")
        kind, key, numel = pid[1].name, pid[2], pid[4]
        if self.kinds.setdefault(key, kind) != kind:
            raise PtFormatError(f"{self.path}: storage {key} is both {self.kinds[key]} and {kind}")
        return _StorageRef(kind, key, numel)

    def load_reduce(self):
        args = self.stack.pop()
        func = self.stack[-1]
        if func is collections.OrderedDict and args == ():
            self.stack[-1] = collections.OrderedDict()
        elif func is _rebuild_tensor_v2 and isinstance(args, tuple) and 4 <= len(args) <= 7:
            grad, hooks = (list(args[4:6]) + [False, None])[:2]
            if not isinstance(grad, bool) or not (hooks is None or (isinstance(hooks, dict) and not hooks)):
                raise PtFormatError(f"{self.path}: a tensor with requires_grad {_short(grad)} and hooks "
                                    f"{_short(hooks)} (plain tensors have none)")
            self.stack[-1] = _rebuild_tensor_v2(*args)
        else:
            raise PtFormatError(f"{self.path}: refusing a call of {_short(func)} with {_short(args)} in the pickle")
    dispatch[pickle.REDUCE[0]] = load_reduce

    def load_build(self):
        state = self.stack.pop()
        if not (isinstance(self.stack[-1], dict) and isinstance(state, dict)):
            raise PtFormatError(f"{self.path}: refusing to set the state of {_short(self.stack[-1])} in the pickle")
        # A module's state dict carries `_metadata` (per-module versions) here: not needed.
    dispatch[pickle.BUILD[0]] = load_build


def _short(x) -> str:
    s = repr(x)
    return s if len(s) <= 80 else s[:77] + "..."


# ---- tensors -------------------------------------------------------------------------------

def _is_int(v) -> bool:
    return type(v) is int


def _tensor(name: str, spec: _TensorSpec, storages: dict, archive: _Archive, root: str, order: str) -> np.ndarray:
    path, lim = archive.path, archive.lim

    def bad(why: str) -> PtFormatError:
        return PtFormatError(f"{path}: tensor {name!r}: {why}")

    ref, offset, size, stride = spec.storage, spec.offset, spec.size, spec.stride
    if not isinstance(ref, _StorageRef):
        raise bad(f"its storage is {_short(ref)}, not a storage of the archive")
    if not (isinstance(size, tuple) and all(_is_int(n) for n in size)):
        raise bad(f"shape {_short(size)} is not a tuple of ints")
    if not (isinstance(stride, tuple) and all(_is_int(s) for s in stride)):
        raise bad(f"strides {_short(stride)} are not a tuple of ints")
    if len(size) != len(stride):
        raise bad(f"shape {size} and strides {stride} differ in length")
    if len(size) > lim.ndim:
        raise bad(f"{len(size)} dimensions, more than the limit of {lim.ndim}")
    if any(n < 0 or n > lim.elements for n in size):
        raise bad(f"shape {size} has a size outside [0, {lim.elements}]")
    if any(s < 0 or s > lim.stride for s in stride):
        raise bad(f"strides {stride} outside [0, {lim.stride}]")
    if not _is_int(offset) or offset < 0:
        raise bad(f"storage offset {_short(offset)} is not an int >= 0")
    numel = math.prod(size)
    if numel > lim.elements:
        raise bad(f"shape {size} has {numel} elements, more than the limit of {lim.elements}")
    dt = np.dtype(_DTYPES[ref.kind]).newbyteorder("<" if order == "little" else ">")
    store = storages.get(ref.key)
    if store is None:
        member = f"{root}/data/{ref.key}"
        raw = archive.read(member, lim.member_bytes)
        if len(raw) != ref.numel * dt.itemsize:
            raise bad(f"storage {ref.key} holds {len(raw)} bytes, the pickle says {ref.numel} elements of "
                      f"{dt.itemsize} bytes ({ref.kind})")
        # bool bytes other than 0 and 1 are not numpy bools: normalise them
        store = np.frombuffer(raw, np.uint8).astype(bool) if dt.kind == "b" else np.frombuffer(raw, dt)
        storages[ref.key] = store
    if numel == 0:
        if offset > len(store):
            raise bad(f"offset {offset} past the end of its storage ({len(store)} elements)")
        return np.zeros(size, dt.newbyteorder("="))
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= len(store):
        raise bad(f"shape {size}, strides {stride} and offset {offset} reach element {last}, its storage "
                  f"{ref.key} holds {len(store)}")
    archive.charge((last + 1 - offset) * dt.itemsize, f"tensor {name!r}")
    seg = store[offset:last + 1].astype(dt.newbyteorder("="), copy=True)
    # The same shape and strides as torch.load(...).numpy() (torch keeps odd strides on
    # size-1 dimensions, and numpy's BLAS picks its kernel by layout), over the copy; every
    # element lies inside it, by the check above.
    return np.lib.stride_tricks.as_strided(seg, shape=size, strides=tuple(s * seg.itemsize for s in stride))


# ---- reading -------------------------------------------------------------------------------

# What zipfile, zlib and the pure-Python unpickler raise on broken bytes.
_BROKEN = (zipfile.BadZipFile, zlib.error, pickle.UnpicklingError, EOFError, struct.error, UnicodeDecodeError,
           IndexError, KeyError, TypeError, ValueError, OverflowError, AttributeError, NotImplementedError,
           RuntimeError, RecursionError, OSError)


def read_state_dict(path: str | Path, limits: Limits = LIMITS) -> dict[str, np.ndarray]:
    """The tensors of a ``torch.save``'d dict, by name, as numpy arrays.

    Raises :class:`PtFormatError` for anything but a state dict of plain tensors within
    `limits`; OSError only for a file that cannot be opened.
    """
    path = Path(path)
    with open(path, "rb") as f:
        try:
            return _read(f, path, limits)
        except PtFormatError:
            raise
        except _BROKEN as e:
            raise PtFormatError(f"{path}: not a readable torch zip archive ({type(e).__name__}: {e})") from None


def _read(f, path: Path, lim: Limits) -> dict[str, np.ndarray]:
    size = f.seek(0, io.SEEK_END)
    if size > lim.file_bytes:
        raise PtFormatError(f"{path}: {size} bytes, more than the limit of {lim.file_bytes}")
    archive = _Archive(f, size, path, lim)
    with archive.zip:
        pkls = [n for n in archive.info if n.endswith("/data.pkl")]
        if len(pkls) != 1:
            raise PtFormatError(f"{path}: expected one */data.pkl in the archive, found {len(pkls)}")
        root = pkls[0][: -len("/data.pkl")]
        order = "little"
        if f"{root}/byteorder" in archive.info:
            order = archive.read(f"{root}/byteorder", 16).decode("ascii").strip()
            if order not in ("little", "big"):
                raise PtFormatError(f"{path}: byteorder {order!r} (expected 'little' or 'big')")
        obj = _Unpickler(archive.read(pkls[0], lim.pickle_bytes), path).load()
        if not isinstance(obj, dict):
            raise PtFormatError(f"{path}: the pickle holds {_short(type(obj))}, not a dict of named tensors")
        if len(obj) > lim.tensors:
            raise PtFormatError(f"{path}: {len(obj)} tensors, more than the limit of {lim.tensors}")
        for k, v in obj.items():
            if not isinstance(k, str) or len(k) > 1024:
                raise PtFormatError(f"{path}: entry {_short(k)} is not a name (a string of at most 1024 characters)")
            if not isinstance(v, _TensorSpec):
                raise PtFormatError(f"{path}: entry {k!r} is {_short(v)}, not a tensor")
        storages: dict[str, np.ndarray] = {}
        return {k: _tensor(k, v, storages, archive, root, order) for k, v in obj.items()}
