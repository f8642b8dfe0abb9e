"""learning.ptfile: a weight file is untrusted input. Crafted files are refused with their
reason, real torch files load exactly as torch loads them, and random damage to a valid file
gives a PtFormatError or arrays that lie inside their own bytes, never anything else."""
import io
import pickle
import struct
import tempfile
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from learning.ptfile import LIMITS, Limits, PtFormatError, read_state_dict

MiB = 1 << 20


# ---- crafting files: a pickle written opcode by opcode, in the archive layout torch uses ---------

def _str(s: str) -> bytes:
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _int(n: int) -> bytes:
    return pickle.dumps(n, protocol=2)[2:-1]


def _tuple(xs) -> bytes:
    return b"(" + b"".join(_int(x) for x in xs) + b"t"


def tensor_pickle(tensors: dict, kind: str = "FloatStorage") -> bytes:
    """name -> (storage key, declared numel, offset, shape, strides): torch's own opcodes."""
    out = [b"\x80\x02}("]
    for name, (key, numel, offset, shape, stride) in tensors.items():
        out += [_str(name), b"ctorch._utils\n_rebuild_tensor_v2\n(",
                b"(", _str("storage"), f"ctorch\n{kind}\n".encode(), _str(key), _str("cpu"), _int(numel), b"tQ",
                _int(offset), _tuple(shape), _tuple(stride), b"\x89ccollections\nOrderedDict\n)RtR"]
    out.append(b"u.")
    return b"".join(out)


def write_pt(path: Path, pkl: bytes, storages: dict | None = None, root: str = "archive",
             extra: dict | None = None) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(f"{root}/data.pkl", pkl)
        z.writestr(f"{root}/byteorder", "little")
        for key, raw in (storages or {}).items():
            z.writestr(f"{root}/data/{key}", raw)
        for name, raw in (extra or {}).items():
            z.writestr(name, raw)
    return path


def floats(n: int) -> bytes:
    return np.arange(n, dtype=np.float32).tobytes()


def refused(path, match: str, limits: Limits = LIMITS):
    with pytest.raises(PtFormatError, match=match) as e:
        read_state_dict(path, limits)
    assert str(path) in str(e.value)  # every refusal names the file
    return str(e.value)


# ---- real files ---------------------------------------------------------------------------

def test_a_crafted_file_in_torchs_layout_reads(tmp_path):
    p = write_pt(tmp_path / "ok.pt", tensor_pickle({"w": ("0", 12, 0, (3, 4), (4, 1)),
                                                    "wt": ("0", 12, 1, (3, 2), (1, 4))}), {"0": floats(12)})
    got = read_state_dict(p)
    assert np.array_equal(got["w"], np.arange(12, dtype=np.float32).reshape(3, 4))
    assert np.array_equal(got["wt"], np.arange(12, dtype=np.float32).reshape(3, 4)[:2, 1:4].T)


def test_real_torch_state_dicts_load_exactly_as_torch_loads_them(tmp_path):
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))
    torch.save(net.state_dict(), tmp_path / "module.pt")  # an OrderedDict with _metadata (BUILD)
    base = torch.arange(24, dtype=torch.float64)
    views = {"expanded": torch.zeros(3).expand(2, 3),                      # stride 0
             "sliced": base[5:17].view(3, 4),                               # storage offset
             "stepped": torch.arange(10)[::3].unsqueeze(0),                 # stride past the storage on a size-1 dim
             "transposed": base.view(4, 6).t(), "half": torch.ones(2, 3, dtype=torch.float16),
             "bool": torch.tensor([True, False]), "int8": torch.tensor([-3, 7], dtype=torch.int8),
             "uint8": torch.tensor([255, 1], dtype=torch.uint8), "int32": torch.tensor([1, -2], dtype=torch.int32),
             "int16": torch.tensor([5], dtype=torch.int16), "scalar": torch.tensor(2.5),
             "empty": torch.zeros(0, 3), "empty_offset": base[24:]}
    torch.save(views, tmp_path / "views.pt")
    for name in ("module.pt", "views.pt"):
        want = {k: v.numpy() for k, v in torch.load(tmp_path / name, weights_only=True).items()}
        got = read_state_dict(tmp_path / name)
        assert list(got) == list(want)
        for k in want:
            assert (got[k].dtype, got[k].shape, got[k].strides) == (want[k].dtype, want[k].shape, want[k].strides), k
            assert np.array_equal(got[k], want[k]), k


# ---- tensors that would read outside their storage ------------------------------------------

def test_a_short_storage_is_refused(tmp_path):
    # The pickle declares 12 floats, the member holds 2 of them.
    p = write_pt(tmp_path / "short.pt", tensor_pickle({"w": ("0", 12, 0, (3, 4), (4, 1))}), {"0": floats(2)})
    msg = refused(p, r"tensor 'w': storage 0 holds 8 bytes, the pickle says 12 elements of 4 bytes")
    assert "FloatStorage" in msg
    # Declared and real sizes agree, but the view reaches past them.
    p = write_pt(tmp_path / "short2.pt", tensor_pickle({"w": ("0", 2, 0, (3, 4), (4, 1))}), {"0": floats(2)})
    refused(p, r"tensor 'w': shape \(3, 4\), strides \(4, 1\) and offset 0 reach element 11, its storage 0 holds 2")
    p = write_pt(tmp_path / "offset.pt", tensor_pickle({"w": ("0", 4, 3, (2,), (1,))}), {"0": floats(4)})
    refused(p, r"tensor 'w': .* offset 3 reach element 4, its storage 0 holds 4")


@pytest.mark.parametrize("stride, why", [((-1,), r"strides \(-1,\) outside \[0, "),
                                         ((1 << 62,), r"strides \(4611686018427387904,\) outside \[0, "),
                                         ((1000,), r".* reach element 1000, its storage 0 holds 4")])
def test_negative_and_huge_strides_are_refused(tmp_path, stride, why):
    p = write_pt(tmp_path / "s.pt", tensor_pickle({"w": ("0", 4, 0, (2,), stride)}), {"0": floats(4)})
    refused(p, r"tensor 'w': " + why)


def test_a_huge_shape_is_refused(tmp_path):
    # Stride 0 would make it a view of one element: the element count is what is refused.
    p = write_pt(tmp_path / "big.pt", tensor_pickle({"w": ("0", 1, 0, (1 << 20, 1 << 20), (0, 0))}), {"0": floats(1)})
    refused(p, r"tensor 'w': shape \(1048576, 1048576\) has 1099511627776 elements, more than the limit of 268435456")
    p = write_pt(tmp_path / "dims.pt", tensor_pickle({"w": ("0", 1, 0, (1,) * 40, (0,) * 40)}), {"0": floats(1)})
    refused(p, r"tensor 'w': 40 dimensions, more than the limit of 16")
    p = write_pt(tmp_path / "neg.pt", tensor_pickle({"w": ("0", 4, 0, (-2, 2), (2, 1))}), {"0": floats(4)})
    refused(p, r"tensor 'w': shape \(-2, 2\) has a size outside")
    p = write_pt(tmp_path / "mismatch.pt", tensor_pickle({"w": ("0", 4, 0, (2, 2), (1,))}), {"0": floats(4)})
    refused(p, r"tensor 'w': shape \(2, 2\) and strides \(1,\) differ in length")


def test_many_views_of_one_storage_cannot_copy_past_the_total(tmp_path):
    views = {f"v{i}": ("0", 4096, 0, (4096,), (1,)) for i in range(10)}
    p = write_pt(tmp_path / "views.pt", tensor_pickle(views), {"0": floats(4096)})
    assert len(read_state_dict(p)) == 10
    refused(p, r"tensor 'v\d' takes the total past the limit of 100000 bytes", Limits(total_bytes=100_000))


def test_a_dtype_outside_the_list_is_refused(tmp_path):
    p = write_pt(tmp_path / "bf16.pt", tensor_pickle({"w": ("0", 2, 0, (2,), (1,))}, kind="BFloat16Storage"),
                 {"0": bytes(4)})
    refused(p, r"refusing storage type torch.BFloat16Storage \(readable dtypes: BoolStorage, ByteStorage")
    p = write_pt(tmp_path / "obj.pt", tensor_pickle({"w": ("0", 2, 0, (2,), (1,))}, kind="UntypedStorage"),
                 {"0": bytes(4)})
    refused(p, r"refusing storage type torch.UntypedStorage")


# ---- the archive ----------------------------------------------------------------------------

def _bomb(path: Path, mib: int) -> Path:
    """A member that decompresses to `mib` MiB of zeros (a few tens of KB on disk)."""
    info = zipfile.ZipInfo("archive/data/0")
    info.compress_type = zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", tensor_pickle({"w": ("0", mib * MiB // 4, 0, (4,), (1,))}))
        with z.open(info, "w") as m:
            chunk = bytes(MiB)
            for _ in range(mib):
                m.write(chunk)
    return path


def _lie_about_size(path: Path, member: str, size: int) -> None:
    """Rewrite the member's uncompressed size in its local header and central directory."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    for sig, at in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        i = data.find(sig)
        while i >= 0:
            n = struct.unpack("<H", data[i + (26 if sig == b"PK\x03\x04" else 28):][:2])[0]
            start = i + (30 if sig == b"PK\x03\x04" else 46)
            if data[start:start + n] == name:
                data[i + at:i + at + 4] = struct.pack("<I", size)
            i = data.find(sig, i + 4)
    path.write_bytes(bytes(data))


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
    except PtFormatError:
        pass
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def test_a_zip_bomb_is_refused_without_being_inflated(tmp_path):
    lim = Limits(member_bytes=MiB)
    p = _bomb(tmp_path / "bomb.pt", 32)
    assert p.stat().st_size < MiB
    refused(p, r"member archive/data/0 declares 33554432 bytes, more than the limit of 1048576", lim)
    assert _peak(lambda: read_state_dict(p, lim)) < MiB // 2
    # A header that claims a small size: the read stops at the cap, whatever the stream holds.
    _lie_about_size(p, "archive/data/0", 1000)
    refused(p, r"not a readable torch zip archive \(BadZipFile: Bad CRC-32|holds \d+ bytes, its header says", lim)
    assert _peak(lambda: read_state_dict(p, lim)) < MiB // 2
    # Each member under its limit, all of them over the total.
    p = write_pt(tmp_path / "total.pt", tensor_pickle({"w": ("0", 4, 0, (4,), (1,))}), {"0": floats(4)},
                 extra={f"archive/pad{i}": bytes(60_000) for i in range(4)})
    assert "w" in read_state_dict(p)
    refused(p, r"the members declare \d+ bytes in all, more than the limit of 100000", Limits(total_bytes=100_000))


def test_a_pickle_bigger_than_its_limit_is_refused(tmp_path):
    p = write_pt(tmp_path / "fat.pt", b"\x80\x02}" + _str("x" * 5000) + b"0.")
    refused(p, r"member archive/data.pkl declares \d+ bytes, more than the limit of 1000", Limits(pickle_bytes=1000))


def test_too_many_entries_are_refused_before_the_directory_is_parsed(tmp_path):
    extra = {f"archive/junk/{i}": b"" for i in range(LIMITS.entries + 1)}
    p = write_pt(tmp_path / "many.pt", tensor_pickle({}), extra=extra)
    refused(p, rf"{LIMITS.entries + 3} entries in the archive, more than the limit of {LIMITS.entries}")
    p = write_pt(tmp_path / "few.pt", tensor_pickle({}), extra={f"archive/junk/{i}": b"" for i in range(20)})
    refused(p, r"22 entries in the archive, more than the limit of 10", Limits(entries=10))
    views = {f"v{i}": ("0", 1, 0, (1,), (1,)) for i in range(5)}
    p = write_pt(tmp_path / "tensors.pt", tensor_pickle(views), {"0": floats(1)})
    refused(p, r"5 tensors, more than the limit of 4", Limits(tensors=4))


def test_a_file_over_its_size_limit_is_refused(tmp_path):
    p = write_pt(tmp_path / "f.pt", tensor_pickle({"w": ("0", 4, 0, (4,), (1,))}), {"0": floats(4)})
    refused(p, r"\d+ bytes, more than the limit of 100", Limits(file_bytes=100))


def test_compression_without_an_output_bound_is_refused(tmp_path):
    p = tmp_path / "bz.pt"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("archive/data.pkl", tensor_pickle({}), compress_type=zipfile.ZIP_BZIP2)
    refused(p, r"member archive/data.pkl uses compression 12 \(only stored or deflated\)")


def test_truncated_and_non_zip_files_are_refused(tmp_path):
    good = write_pt(tmp_path / "good.pt", tensor_pickle({"w": ("0", 12, 0, (3, 4), (4, 1))}), {"0": floats(12)})
    raw = good.read_bytes()
    assert "w" in read_state_dict(good)
    cut = tmp_path / "cut.pt"
    for n in range(0, len(raw), 7):
        cut.write_bytes(raw[:n])
        with pytest.raises(PtFormatError, match=str(cut)):
            read_state_dict(cut)
    (tmp_path / "junk.pt").write_bytes(b"not a zip")
    refused(tmp_path / "junk.pt", "not a torch zip archive")
    (tmp_path / "empty.pt").write_bytes(b"")
    refused(tmp_path / "empty.pt", "not a torch zip archive")
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    refused(tmp_path / "noise.pt", "not a torch zip archive")
    with pytest.raises(FileNotFoundError):
        read_state_dict(tmp_path / "absent.pt")


# ---- the pickle -----------------------------------------------------------------------------

def test_a_pickle_that_tries_to_run_code_is_refused_and_runs_nothing(tmp_path):
    mark = tmp_path / "pwned"
    cmd = _str(f"touch {mark}")
    attempts = {
        "global": (b"\x80\x02cos\nsystem\n" + cmd + b"\x85R.", r"refusing os.system in the pickle"),
        "posix": (b"\x80\x02cposix\nsystem\n" + cmd + b"\x85R.", r"refusing posix.system in the pickle"),
        "stack_global": (b"\x80\x04" + _str("os") + _str("system") + b"\x93" + cmd + b"\x85R.",
                         r"refusing os.system in the pickle"),
        "builtins": (pickle.dumps({"x": print}), r"refusing builtins.print"),
        "inst": (b"(" + cmd + b"ios\nsystem\n.", r"refusing pickle opcode INST"),
        "obj": (b"\x80\x02(cos\nsystem\n" + cmd + b"o.", r"refusing os.system"),
        "newobj": (b"\x80\x02ccollections\nOrderedDict\n)\x81.", r"refusing pickle opcode NEWOBJ"),
        "ext": (b"\x80\x02\x82\x01)R.", r"refusing pickle opcode EXT1"),
        # An allowed callable with arguments it is never given in a state dict.
        "reduce_args": (b"\x80\x02ccollections\nOrderedDict\n(" + _str("ab") + b"tR.",
                        r"refusing a call of <class 'collections.OrderedDict'>"),
        "storage_call": (b"\x80\x02ctorch\nFloatStorage\n)R.", r"refusing a call of _StorageType"),
        "build": (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n}b.", r"refusing to set the state of <function"),
        "list": (b"\x80\x02]" + _str("x") + b"a.", r"refusing pickle opcode EMPTY_LIST"),
        "persid": (b"\x80\x02" + _str("x") + b"Q.", r"unexpected persistent id 'x'"),
        "grad": (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(NNNNK\x01NtR.",
                 r"a tensor with requires_grad 1 and hooks None"),
        "hooks": (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(NNNN\x89}" + _str("h") + b"NstR.",
                  r"a tensor with requires_grad False and hooks \{'h': None\}"),
        "not_a_dict": (b"\x80\x02)" + b".", r"the pickle holds <class 'tuple'>, not a dict of named tensors"),
        "not_a_tensor": (b"\x80\x02}" + _str("w") + _int(3) + b"s.", r"entry 'w' is 3, not a tensor"),
        "bad_memo": (b"\x80\x02h\x05.", r"not a readable torch zip archive \(UnpicklingError: Memo value not found"),
        "no_stop": (b"\x80\x02}", r"not a readable torch zip archive \(EOFError"),
    }
    for name, (pkl, why) in attempts.items():
        p = write_pt(tmp_path / f"{name}.pt", pkl)
        refused(p, why)
    assert not mark.exists()


# ---- fuzzing --------------------------------------------------------------------------------

def _base_files() -> dict[str, bytes]:
    """Two valid files to damage: a crafted one and one torch wrote."""
    d = Path(tempfile.mkdtemp(prefix="ptfuzz-"))
    crafted = write_pt(d / "c.pt", tensor_pickle({"w": ("0", 12, 0, (3, 4), (4, 1)), "t": ("0", 12, 2, (2, 3), (1, 4)),
                                                  "b": ("1", 3, 0, (3,), (1,))}), {"0": floats(12), "1": floats(3)})
    out = {"crafted": crafted.read_bytes()}
    try:
        import torch
        torch.save({"w": torch.arange(12.0).view(3, 4), "t": torch.arange(6).view(2, 3).t(), "e": torch.zeros(2).expand(3, 2)},
                   d / "t.pt")
        out["torch"] = (d / "t.pt").read_bytes()
    except ImportError:
        pass
    return out


BASE = _base_files()
FUZZ_DIR = Path(tempfile.mkdtemp(prefix="ptfuzz-"))
FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])


def _members(raw: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        return {n: z.read(n) for n in z.namelist()}


def _zipped(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    return buf.getvalue()


def _check_bounded(raw: bytes, name: str) -> None:
    """The property: PtFormatError, or arrays whose every element lies in their own copy."""
    p = FUZZ_DIR / f"{name}.pt"
    p.write_bytes(raw)
    try:
        got = read_state_dict(p)
    except PtFormatError:
        return
    assert isinstance(got, dict)
    for k, a in got.items():
        assert isinstance(a, np.ndarray), k
        if a.size == 0:
            continue
        owner = a
        while isinstance(owner.base, np.ndarray):
            owner = owner.base
        lo, hi = np.lib.array_utils.byte_bounds(a)
        olo, ohi = np.lib.array_utils.byte_bounds(owner)
        assert olo <= lo and hi <= ohi, f"{k} reads outside its own bytes"
        assert owner.nbytes <= len(raw) * 8 + 64  # a copy of stored bytes, not of the heap
        np.asarray(a, dtype=np.float64).sum()  # touch every element


mutations = hs.lists(hs.tuples(hs.integers(0, 1 << 16), hs.integers(0, 255)), min_size=1, max_size=12)


@pytest.mark.parametrize("which", sorted(BASE))
@FUZZ
@given(muts=mutations, cut=hs.one_of(hs.none(), hs.integers(0, 1 << 16)))
def test_fuzz_damaged_files(which, muts, cut):
    raw = bytearray(BASE[which])
    for at, b in muts:
        raw[at % len(raw)] = b
    if cut is not None:
        raw = raw[:cut % (len(raw) + 1)]
    _check_bounded(bytes(raw), f"raw-{which}")


@pytest.mark.parametrize("which", sorted(BASE))
@FUZZ
@given(muts=mutations, cut=hs.one_of(hs.none(), hs.integers(0, 1 << 12)), grow=hs.binary(max_size=8))
def test_fuzz_damaged_pickles_in_sound_archives(which, muts, cut, grow):
    # Zip checksums refuse most raw damage before the pickle is read: re-zip it, so the
    # unpickler and the tensor checks see the damaged bytes themselves.
    members = _members(BASE[which])
    pk = next(n for n in members if n.endswith("data.pkl"))
    raw = bytearray(members[pk])
    for at, b in muts:
        raw[at % len(raw)] = b
    if cut is not None:
        raw = raw[:cut % (len(raw) + 1)]
    members[pk] = bytes(raw) + grow
    _check_bounded(_zipped(members), f"pkl-{which}")


@pytest.mark.parametrize("which", sorted(BASE))
@settings(FUZZ, max_examples=100)
@given(sizes=hs.lists(hs.integers(0, 200), min_size=1, max_size=4), data=hs.data())
def test_fuzz_storages_of_the_wrong_size(which, sizes, data):
    members = _members(BASE[which])
    stores = sorted(n for n in members if "/data/" in n and not n.endswith("serialization_id"))
    for n, size in zip(stores, sizes):
        members[n] = data.draw(hs.binary(min_size=size, max_size=size))
    _check_bounded(_zipped(members), f"store-{which}")
