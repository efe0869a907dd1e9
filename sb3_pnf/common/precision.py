"""Which numeric precision a model runs in: fp32, bf16 autocast, or ``"auto"`` (bf16 only where it pays).

bfloat16 is fast only where the device computes it natively: on CPUs with AVX512_BF16 or AMX (Intel Cooper Lake /
Sapphire Rapids and later, AMD Zen 4 and later) and on CUDA GPUs of compute capability 8.0 and later. Elsewhere torch
emulates it and a bf16 run is several times *slower* than fp32 (measured at the CPU study's sizes on an AVX2-only
AMD EPYC: 0.13 x fp32). ``"auto"`` therefore asks the hardware first and, where bf16 is native, times both precisions at
the model's own shapes before choosing bf16.

The decision (:func:`choose_precision`) is a pure function of the device's capability and the timings, so it is
tested without timing anything; :func:`detect_capability` and the model's short measurement feed it.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import torch as th

#: The ``precision`` values of COMBO / COMBOPnF.
PRECISIONS = ("fp32", "bf16", "auto")

#: CPU flags (``/proc/cpuinfo``) of native bfloat16 arithmetic: AVX512_BF16 dot products or AMX tiles.
NATIVE_BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")

#: ``"auto"`` picks bf16 only if it measured at least this much faster than fp32 (bf16 rounds the matmul inputs to
#: 8 mantissa bits: a gain within timing noise is not worth it).
MIN_BF16_SPEEDUP = 1.1

#: What an explicit bf16 costs where it is emulated, measured at the CPU study's sizes (studies/cpu.yml) on an
#: AVX2-only AMD EPYC: 14 steps/s against 107 in fp32.
EMULATED_BF16_SLOWDOWN = 0.13


@dataclasses.dataclass(frozen=True)
class DeviceCapability:
    """
    What a device can do in bfloat16.

    :param device_type: "cpu", "cuda", ...
    :param native_bf16: bfloat16 matmuls run in hardware (not emulated)
    :param detail: how that was found (CPU flags, GPU name), for logs and benchmark metadata
    """

    device_type: str
    native_bf16: bool
    detail: str


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from ``/proc/cpuinfo`` (Linux); empty where that file does not exist."""
    try:
        with open("/proc/cpuinfo") as file:
            for line in file:
                if line.startswith("flags"):
                    return frozenset(line.partition(":")[2].split())
    except OSError:
        pass
    return frozenset()


def _cpu_capability(flags: frozenset[str], torch_capability: str) -> DeviceCapability:
    native = [flag for flag in NATIVE_BF16_CPU_FLAGS if flag in flags]
    detail = f"torch CPU capability {torch_capability}; " + (
        f"native bf16 ({', '.join(native)})" if native else "no AVX512_BF16 / AMX: bf16 is emulated"
    )
    return DeviceCapability("cpu", bool(native), detail)


@functools.lru_cache(maxsize=8)
def detect_capability(device: th.device | str) -> DeviceCapability:
    """
    The bfloat16 capability of ``device`` (cached: the hardware does not change while the process runs).

    CPU: the ``avx512_bf16`` / ``amx_bf16`` flags (``torch.backends.cpu.get_cpu_capability()`` names the vector width,
    AVX2 / AVX512, but not bf16 support, so it is only recorded). CUDA: ``torch.cuda.is_bf16_supported`` without
    emulation. Other devices are reported as not native.
    """
    device = th.device(device)
    if device.type == "cpu":
        return _cpu_capability(cpu_flags(), th.backends.cpu.get_cpu_capability())
    if device.type == "cuda":
        try:
            native = bool(th.cuda.is_bf16_supported(including_emulation=False))
        except TypeError:  # torch without the argument
            native = bool(th.cuda.is_bf16_supported())
        name = th.cuda.get_device_name(device) if th.cuda.is_available() else "no CUDA device"
        return DeviceCapability("cuda", native, f"{name}; " + ("native bf16" if native else "bf16 emulated"))
    return DeviceCapability(device.type, False, f"bf16 support of '{device.type}' devices is not detected")


def choose_precision(
    requested: str, capability: DeviceCapability, timings: dict[str, float] | None = None
) -> tuple[str, str]:
    """
    The precision a model runs in, and why.

    * ``"fp32"`` and ``"bf16"`` are kept as asked (an emulated bf16 is the caller's choice; see
      :func:`warn_emulated_bf16`).
    * ``"auto"``: fp32 where bf16 is not native; where it is, bf16 only if ``timings`` show it at least
      :data:`MIN_BF16_SPEEDUP` times faster than fp32 at the model's shapes.

    :param requested: "fp32", "bf16" or "auto"
    :param capability: the device's :class:`DeviceCapability`
    :param timings: seconds of the same work in each precision, ``{"fp32": s, "bf16": s}``; needed only for "auto" on
        a device with native bf16 (without them, fp32)
    :return: (``"fp32"`` or ``"bf16"``, a one-line reason)
    """
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {requested!r}.")
    if requested != "auto":
        return requested, "as requested"
    if not capability.native_bf16:
        return "fp32", f"auto: {capability.device_type} has no native bf16 ({capability.detail})"
    if not timings or not timings.get("fp32") or not timings.get("bf16"):
        return "fp32", "auto: native bf16, but no timing to compare"
    speedup = timings["fp32"] / timings["bf16"]
    if speedup >= MIN_BF16_SPEEDUP:
        return "bf16", f"auto: native bf16 measured {speedup:.2f} x fp32 at the model's shapes"
    return "fp32", f"auto: native bf16 measured only {speedup:.2f} x fp32 at the model's shapes (< {MIN_BF16_SPEEDUP})"


_warned_emulated: set[str] = set()


def warn_emulated_bf16(capability: DeviceCapability) -> bool:
    """
    Warn (once per process and device type) that an explicit bf16 runs emulated on this device.

    :return: whether a warning was issued
    """
    if capability.native_bf16 or capability.device_type in _warned_emulated:
        return False
    _warned_emulated.add(capability.device_type)
    warnings.warn(
        f"precision='bf16' on a {capability.device_type} without native bfloat16 ({capability.detail}): torch emulates "
        f"it, so training runs several times slower than in fp32 (measured {EMULATED_BF16_SLOWDOWN:.2f} x fp32 at the "
        "CPU study's sizes on an AVX2-only CPU), with bf16's lower matmul accuracy. Use precision='fp32', or 'auto' to "
        "take bf16 only where the hardware has it and it measures faster.",
        UserWarning,
        stacklevel=3,
    )
    return True
