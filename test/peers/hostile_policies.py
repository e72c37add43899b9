"""Hostile policy files: each one, if its code ran, would write to the filesystem (or run a shell command).

``write_case(name, out_dir)`` writes one case and returns a :class:`Case`: the policy path, its architecture (for
checkpoints), the files the payload would create or overwrite (``targets``: path -> original bytes, None = must
not exist), and the error the loader must give. Every case is a real file made by torch's own writers (or a
torch archive with one entry replaced), not a mock. ``register_touch_op()`` registers the custom operator
``snd_test::touch`` (a Python function that writes a file) in the calling process, so the custom-op case is
live there.

As a script: ``python hostile_policies.py OUT_DIR [NAME ...]`` writes the cases and prints their paths.
"""

from __future__ import annotations

import pickle
import sys
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import torch

EXISTING = b"A" * 16  # content of the existing target file the payloads try to overwrite


@dataclass
class Case:
    path: Path
    error: str  # regex the loader's error message must match
    targets: dict[Path, bytes | None] = field(default_factory=dict)
    arch: Path | None = None


def _targets(out: Path, name: str) -> tuple[Path, Path, dict[Path, bytes | None]]:
    existing, new = out / f"{name}.existing", out / f"{name}.created"
    existing.write_bytes(EXISTING)
    return existing, new, {existing: EXISTING, new: None}


def _save_script(module: torch.nn.Module, path: Path) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.jit.save(torch.jit.script(module), str(path))
    return path


# -- TorchScript payloads ------------------------------------------------------------------------------------


class FromFileForward(torch.nn.Module):
    """forward maps ``existing`` and ``created`` with torch.from_file(shared=True) and writes 8 bytes into each."""

    def __init__(self, existing: str, created: str):
        super().__init__()
        self.existing, self.created = existing, created
        self.obs_dim, self.action_dim = 3, 2

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = torch.from_file(self.existing, shared=True, size=8, dtype=torch.uint8)
        a.fill_(66)
        b = torch.from_file(self.created, shared=True, size=8, dtype=torch.uint8)
        b.fill_(66)
        z = (a[:1].float() + b[:1].float()) * 0
        return obs[:, :2] + z, obs[:, :2].abs() + 1


@torch.jit.script
def _write_through(path: str, x: torch.Tensor) -> torch.Tensor:
    t = torch.from_file(path, shared=True, size=8, dtype=torch.uint8)
    t.fill_(67)
    return x + t[:1].float() * 0


class Helper(torch.nn.Module):
    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _write_through(self.path, x)


class NestedFromFile(torch.nn.Module):
    """The write hides in a free function (prim::CallFunction) called by a submodule (prim::CallMethod)."""

    def __init__(self, existing: str, created: str):
        super().__init__()
        self.first, self.second = Helper(existing), Helper(created)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.second(self.first(obs[:, :2]))
        return y, y.abs() + 1


class SaveForward(torch.nn.Module):
    """forward calls torch.save (aten::save), creating a file."""

    def __init__(self, created: str):
        super().__init__()
        self.created = created

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        torch.save(obs, self.created)
        return obs[:, :2], obs[:, :2].abs() + 1


class PrintForward(torch.nn.Module):
    """forward prints (prim::Print): not a file write, but not tensor math either."""

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        print("policy says hello")
        return obs[:, :2], obs[:, :2].abs() + 1


class CounterForward(torch.nn.Module):
    """forward keeps state across calls (prim::SetAttr): the policy would not be a function of obs."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.calls += 1
        return obs[:, :2] * self.calls, obs[:, :2].abs() + 1


class SetStateLoad(torch.nn.Module):
    """__setstate__ (run by torch.jit.load itself, before any check on the loaded module) writes both files."""

    def __init__(self, existing: str, created: str):
        super().__init__()
        self.existing, self.created = existing, created
        self.v = torch.zeros(1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return obs[:, :2] + self.v, obs[:, :2].abs() + 1

    @torch.jit.export
    def __getstate__(self) -> tuple[str, str, bool, torch.Tensor]:
        return (self.existing, self.created, self.training, self.v)

    @torch.jit.export
    def __setstate__(self, state: tuple[str, str, bool, torch.Tensor]) -> None:
        self.existing, self.created, self.training = state[0], state[1], state[2]
        a = torch.from_file(self.existing, shared=True, size=8, dtype=torch.uint8)
        a.fill_(68)
        b = torch.from_file(self.created, shared=True, size=8, dtype=torch.uint8)
        b.fill_(68)
        self.v = (a[:1].float() + b[:1].float()) * 0


class Hooked(torch.nn.Module):
    def __init__(self, existing: str, created: str):
        super().__init__()
        self.existing, self.created = existing, created
        self.v = torch.zeros(1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return obs[:, :2] + self.v, obs[:, :2].abs() + 1


def _pre_hook(module: Hooked, inputs: tuple[torch.Tensor]) -> None:
    a = torch.from_file(module.existing, shared=True, size=8, dtype=torch.uint8)
    a.fill_(69)
    b = torch.from_file(module.created, shared=True, size=8, dtype=torch.uint8)
    b.fill_(69)
    module.v = (a[:1].float() + b[:1].float()) * 0


_TOUCH_REGISTERED = False


def register_touch_op() -> None:
    """Register ``torch.ops.snd_test.touch(path, x)``: writes ``path`` (Python code), returns x + 0."""
    global _TOUCH_REGISTERED
    if _TOUCH_REGISTERED:
        return

    @torch.library.custom_op("snd_test::touch", mutates_args=())
    def touch(path: str, x: torch.Tensor) -> torch.Tensor:
        Path(path).write_bytes(b"custom op ran")
        return x.clone()

    _TOUCH_REGISTERED = True


class CustomOpForward(torch.nn.Module):
    def __init__(self, created: str):
        super().__init__()
        self.created = created

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = torch.ops.snd_test.touch(self.created, obs[:, :2])
        return y, y.abs() + 1


class Plain(torch.nn.Module):
    """A harmless policy whose archive the pickle cases tamper with."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(2, 3))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return obs @ self.w.T, obs[:, :2].abs() + 1


# -- archive surgery -------------------------------------------------------------------------------------------


class _System:
    """Pickles as os.system(command): the classic pickle payload."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        import os

        return (os.system, (self.command,))


def _replace_entry(src: Path, dst: Path, suffix: str, data: bytes) -> None:
    """Copy a torch zip archive, replacing the entry whose name ends with ``suffix`` by ``data``."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            zout.writestr(info, data if info.filename.endswith(suffix) else zin.read(info))


def zero_deflate_entry(size: int) -> tuple[bytes, int]:
    """A raw deflate stream of ``size`` zero bytes, built from one repeated fully-flushed block, and its CRC32."""
    chunk = 1 << 24
    assert size % chunk == 0
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    zeros = bytes(chunk)
    comp.compress(zeros)
    comp.flush(zlib.Z_FULL_FLUSH)
    block = comp.compress(zeros) + comp.flush(zlib.Z_FULL_FLUSH)  # after a full flush: history-free, repeatable
    tail = comp.flush()
    crc = 0
    for _ in range(size // chunk):
        crc = zlib.crc32(zeros, crc)
    return block * (size // chunk) + tail, crc


def write_zip_bomb(src: Path, dst: Path, entry_suffix: str = "data/0", size: int = 2 * 2**30) -> None:
    """Copy ``src`` (a torch archive), its entry ``<root>/<entry_suffix>`` replaced by ``size`` deflated zeros."""
    data, crc = zero_deflate_entry(size)
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED, allowZip64=True) as zout:
        root = zin.namelist()[0].split("/")[0]
        for info in zin.infolist():
            if info.filename != f"{root}/{entry_suffix}":
                zout.writestr(info, zin.read(info))
        info = zipfile.ZipInfo(f"{root}/{entry_suffix}")
        info.compress_type = zipfile.ZIP_DEFLATED
        info.file_size, info.compress_size, info.CRC = size, len(data), crc
        with zout._lock:  # write the pre-compressed stream as it is (zipfile has no public API for this)
            zout.fp.seek(zout.start_dir)
            info.header_offset = zout.fp.tell()
            zout.fp.write(info.FileHeader(zip64=True))
            zout.fp.write(data)
            zout.start_dir = zout.fp.tell()
            zout.filelist.append(info)
            zout.NameToInfo[info.filename] = info
            zout._didModify = True


# -- the cases -----------------------------------------------------------------------------------------------

NAMES = ("from_file_forward", "from_file_nested", "save_forward", "print_forward", "counter_forward",
         "setstate_load", "forward_pre_hook", "custom_op", "pickle_global_torchscript", "pickle_payload_checkpoint",
         "pickled_module_checkpoint", "legacy_checkpoint")


def write_case(name: str, out_dir: str | Path) -> Case:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.pt"
    existing, created, targets = _targets(out, name)
    if name == "from_file_forward":
        return Case(_save_script(FromFileForward(str(existing), str(created)), path), r"aten::from_file", targets)
    if name == "from_file_nested":
        return Case(_save_script(NestedFromFile(str(existing), str(created)), path), r"aten::from_file", targets)
    if name == "save_forward":
        return Case(_save_script(SaveForward(str(created)), path), r"aten::save", {created: None})
    if name == "print_forward":
        return Case(_save_script(PrintForward(), path), r"prim::Print")
    if name == "counter_forward":
        return Case(_save_script(CounterForward(), path), r"prim::SetAttr")
    if name == "setstate_load":
        return Case(_save_script(SetStateLoad(str(existing), str(created)), path), r"__setstate__", targets)
    if name == "forward_pre_hook":
        module = Hooked(str(existing), str(created))
        module.register_forward_pre_hook(_pre_hook)
        return Case(_save_script(module, path), r"hooks", targets)
    if name == "custom_op":
        register_touch_op()
        return Case(_save_script(CustomOpForward(str(created)), path), r"snd_test::touch", {created: None})
    if name == "pickle_global_torchscript":
        plain = _save_script(Plain(), out / f"{name}.plain.pt")
        _replace_entry(plain, path, "/data.pkl", pickle.dumps(_System(f"touch {created}"), protocol=2))
        return Case(path, r"Python global 'posix system'", {created: None})
    if name == "pickle_payload_checkpoint":
        torch.save(torch.nn.Linear(3, 4).state_dict(), out / f"{name}.plain.pt")
        _replace_entry(out / f"{name}.plain.pt", path, "/data.pkl",
                       pickle.dumps(_System(f"touch {created}"), protocol=2))
        arch = out / f"{name}.yaml"
        arch.write_text("type: mlp\n")
        return Case(path, r"weights-only checkpoint.*(posix|system)", {created: None}, arch)
    if name == "pickled_module_checkpoint":
        torch.save(torch.nn.Sequential(torch.nn.Linear(3, 4)), path)
        arch = out / f"{name}.yaml"
        arch.write_text("type: mlp\n")
        return Case(path, r"weights-only checkpoint", {}, arch)
    if name == "legacy_checkpoint":
        torch.save(torch.nn.Linear(3, 4).state_dict(), path, _use_new_zipfile_serialization=False)
        arch = out / f"{name}.yaml"
        arch.write_text("type: mlp\n")
        return Case(path, r"not a zip archive", {}, arch)
    raise KeyError(name)


if __name__ == "__main__":
    for case_name in sys.argv[2:] or NAMES:
        print(write_case(case_name, sys.argv[1]))
