"""The machine a run computes on, and the precision ``trainer.precision: auto`` picks for it.

bf16 pays only where the device computes it natively: a CUDA GPU with bf16 (Ampere and newer), or a
CPU whose oneDNN kernels use AMX or AVX512-BF16 (Intel Cooper Lake, Sapphire Rapids and newer; AMD
Zen 4 and newer). Elsewhere PyTorch emulates it with reference kernels: on a 2-core AMD EPYC (Zen 3,
AVX2) a demo training step took 90 s in bf16-mixed against 1.4 s in fp32. So ``auto`` resolves to

- ``bf16-mixed`` on a CPU with native bf16 and on a CUDA GPU with bf16,
- ``16-mixed`` on a CUDA GPU without bf16,
- ``32-true`` on any other CPU (and any other accelerator).

The decision reads only the hardware and the two variables that cap what PyTorch's kernels use
(``ONEDNN_MAX_CPU_ISA`` for oneDNN, ``ATEN_CPU_CAPABILITY`` for ATen's vectorised loops), so it is the
same for every run on a machine. ``describe_machine`` gives what ``results.json`` records of it.
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

PRECISIONS = ("auto", "32-true", "bf16-mixed", "16-mixed", "bf16-true", "16-true", "64-true")
"""The values ``trainer.precision`` accepts (Lightning's names, plus ``auto``)."""

BF16_PRECISIONS = ("bf16-mixed", "bf16-true")

# oneDNN ISA caps (ONEDNN_MAX_CPU_ISA) under which its bf16 kernels still run natively
_ONEDNN_BF16_CAPS = {"ALL", "AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX512_CORE_AMX_FP16",
                     "AVX10_1_512", "AVX10_1_512_AMX", "AVX10_1_512_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2"}


@dataclass(frozen=True)
class Machine:
    """What a run computes on (the values ``results.json`` records under ``device``)."""

    accelerator: str
    """'cpu' or 'cuda'."""
    name: str
    """CPU model name (as lscpu prints it) or GPU name."""
    isa: str
    """CPU: ATen's vector level ('AVX2', 'AVX512', 'DEFAULT', ...) plus the bf16 extensions found
    ('+AMX', '+AVX512-BF16'); GPU: the compute capability ('sm_90')."""
    cores: int
    """CPU cores the process may use (os.sched_getaffinity), or the GPU count."""
    torch_threads: int
    """torch.get_num_threads() of this process."""
    native_bf16: bool
    """Whether bf16 runs in hardware here (not emulated)."""
    bf16_note: str
    """Why (e.g. 'AVX2, no AMX or AVX512-BF16', 'AMX', 'capped by ONEDNN_MAX_CPU_ISA=AVX2')."""

    def as_dict(self) -> dict:
        return asdict(self)

    def words(self) -> str:
        """'CPU "AMD EPYC", AVX2, no native bf16' and the like."""
        kind = "CPU" if self.accelerator == "cpu" else "GPU"
        return f'{kind} "{self.name}", {self.bf16_note}'


def cpu_model_name() -> str:
    """The CPU's model name, as ``lscpu`` prints it (from /proc/cpuinfo on Linux)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_bf16_extensions() -> dict[str, bool]:
    """{'amx': ..., 'avx512_bf16': ...}: the CPU's bf16 instruction sets, as PyTorch detects them."""
    cpu = getattr(torch, "cpu", None)
    amx = bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)())
    avx = bool(getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())
    return {"amx": amx, "avx512_bf16": avx}


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


X86_MACHINES = ("x86_64", "amd64", "i386", "i486", "i586", "i686", "x86")
"""``platform.machine()`` names (lower case) of x86 CPUs, the only ones with AVX vector levels."""


@functools.cache
def avx2_or_below() -> bool:
    """Whether oneDNN computes at an x86 vector level of AVX2 or below here: ``ONEDNN_MAX_CPU_ISA`` where it
    caps oneDNN, else ATen's CPU capability (the machines measured: AMD EPYC Zen 3, AVX2). False on a CPU
    that is not x86 (ARM, POWER, RISC-V: their capability reads 'DEFAULT' or 'SVE256', not an AVX level,
    and the rule measured on x86 does not carry over)."""
    if platform.machine().lower() not in X86_MACHINES:
        return False
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    if cap and cap not in ("DEFAULT", "ALL"):
        return not cap.startswith(("AVX512", "AVX10"))
    return not str(torch.backends.cpu.get_cpu_capability()).upper().startswith("AVX512")


def describe_cpu() -> Machine:
    """This process's CPU: model name, vector level, cores, threads and whether bf16 is native."""
    ext = cpu_bf16_extensions()
    level = str(torch.backends.cpu.get_cpu_capability())
    found = [name for name, key in (("AMX", "amx"), ("AVX512-BF16", "avx512_bf16")) if ext[key]]
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    if found and cap and cap not in _ONEDNN_BF16_CAPS:
        native, note = False, f"{level}, {'+'.join(found)} capped by ONEDNN_MAX_CPU_ISA={cap}, no native bf16"
    elif found:
        native, note = True, f"{level}, {' and '.join(found)}, native bf16"
    else:
        native, note = False, f"{level}, no AMX or AVX512-BF16, no native bf16"
    isa = level + "".join("+" + f for f in found)
    return Machine("cpu", cpu_model_name(), isa, _cores(), torch.get_num_threads(), native, note)


def describe_cuda(index: int = 0) -> Machine:
    """CUDA GPU ``index``: name, compute capability and whether it has bf16."""
    major, minor = torch.cuda.get_device_capability(index)
    native = bool(torch.cuda.is_bf16_supported())
    note = f"sm_{major}{minor}, " + ("native bf16" if native else "no bf16")
    return Machine("cuda", torch.cuda.get_device_name(index), f"sm_{major}{minor}", torch.cuda.device_count(),
                   torch.get_num_threads(), native, note)


def accelerator_of(accelerator: str) -> str:
    """The trainer's accelerator ('auto', 'cpu', 'gpu', 'cuda', ...) as 'cpu' or 'cuda' (else as given)."""
    a = str(accelerator).lower()
    if a == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return "cuda" if a in ("gpu", "cuda") else a


def describe_machine(accelerator: str = "auto") -> Machine:
    """The machine a run with ``trainer.accelerator=accelerator`` computes on."""
    acc = accelerator_of(accelerator)
    if acc == "cuda" and torch.cuda.is_available():
        return describe_cuda()
    return describe_cpu()


def choose_precision(machine: Machine) -> str:
    """What ``auto`` resolves to on ``machine`` (see the module docstring)."""
    if machine.native_bf16:
        return "bf16-mixed"
    return "16-mixed" if machine.accelerator == "cuda" else "32-true"


def emulated_bf16_warning(requested: str, machine: Machine) -> str:
    """The warning for an explicit bf16 precision on a CPU that emulates it."""
    return (f"warning: precision {requested} on {machine.words()}: bf16 is emulated here, a demo training step is about 60x slower "
            f"than in fp32 on an AVX2 CPU; use trainer.precision=auto (32-true on this machine)")


def resolve_precision(requested: str, machine: Machine) -> tuple[str, str | None]:
    """(Lightning precision, one line to print or None) for ``requested`` on ``machine``.

    ``auto`` -> the choice and why; an explicit bf16 on a CPU without native bf16 -> that precision
    with a warning; anything else passes through silently.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"trainer.precision={requested!r}: must be one of {list(PRECISIONS)}")
    if requested == "auto":
        chosen = choose_precision(machine)
        return chosen, f"precision auto -> {chosen} ({machine.words()})"
    if requested in BF16_PRECISIONS and machine.accelerator == "cpu" and not machine.native_bf16:
        return requested, emulated_bf16_warning(requested, machine)
    return requested, None


@functools.lru_cache(maxsize=None)
def _say_once(line: str) -> None:
    print(f"[h3o] {line}", file=sys.stderr if line.startswith("warning") else sys.stdout, flush=True)


def resolve_and_report(requested: str, accelerator: str = "auto") -> tuple[str, Machine]:
    """``resolve_precision`` on this machine, printing its line once per process; returns (precision, machine)."""
    machine = describe_machine(accelerator)
    chosen, line = resolve_precision(requested, machine)
    if line:
        _say_once(line)
    return chosen, machine


AMP_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}
"""Autocast names and their dtypes ('none': no autocast, fp32)."""


def autocast_ctx(device: str, amp: str):
    """The autocast context of ``amp`` ('none', 'bf16', 'fp16') on ``device`` ('cpu', 'cuda[:i]')."""
    dtype = AMP_DTYPES[amp]
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda" if str(device).startswith("cuda") else "cpu", dtype=dtype)


def amp_of_precision(precision: str) -> str:
    """The autocast name ('none', 'bf16', 'fp16') of a resolved Lightning precision."""
    if precision.startswith("bf16"):
        return "bf16"
    if precision.startswith("16"):
        return "fp16"
    return "none"
