"""
``precision``: the rule of ``"auto"`` on injected capabilities and timings (nothing is timed here), an "auto" model
saves and loads with the precision it chose, an explicit bf16 on a device without native bf16 warns once, and the
choice is logged.
"""

from __future__ import annotations

import csv
import warnings

import pytest
from conftest import TINY_KWARGS
from stable_baselines3.common.logger import configure

import sb3_pnf.combo.precision as combo_module
from sb3_pnf import COMBO
from sb3_pnf.common import precision
from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.common.precision import MIN_BF16_SPEEDUP, DeviceCapability, choose_precision

NATIVE = DeviceCapability("cpu", True, "test: native bf16")
EMULATED = DeviceCapability("cpu", False, "test: no AVX512_BF16 / AMX")


# ----------------------------------------------------------------------------------------------------- the rule
def test_explicit_precisions_are_kept_whatever_the_hardware():
    for capability in (NATIVE, EMULATED):
        assert choose_precision("fp32", capability)[0] == "fp32"
        assert choose_precision("bf16", capability)[0] == "bf16"


def test_auto_is_fp32_without_native_bf16_even_if_bf16_timed_faster():
    chosen, reason = choose_precision("auto", EMULATED, {"fp32": 1.0, "bf16": 0.1})
    assert chosen == "fp32" and "no native bf16" in reason


@pytest.mark.parametrize(
    ("timings", "expected"),
    [
        ({"fp32": 1.0, "bf16": 0.5}, "bf16"),  # 2 x faster
        ({"fp32": 1.0, "bf16": 1.0 / MIN_BF16_SPEEDUP}, "bf16"),  # exactly the required gain
        ({"fp32": 1.0, "bf16": 0.95}, "fp32"),  # faster, but within noise
        ({"fp32": 1.0, "bf16": 7.7}, "fp32"),  # slower (emulated-like)
        (None, "fp32"),  # native, but nothing measured
    ],
)
def test_auto_with_native_bf16_follows_the_timings(timings, expected):
    assert choose_precision("auto", NATIVE, timings)[0] == expected


def test_unknown_precision_is_rejected():
    with pytest.raises(ValueError, match="precision must be one of"):
        choose_precision("fp16", NATIVE)


@pytest.mark.parametrize(
    ("flags", "native"),
    [
        ({"avx2", "fma"}, False),
        ({"avx2", "avx512f", "avx512bw"}, False),  # AVX-512 without its bf16 extension
        ({"avx512f", "avx512_bf16"}, True),
        ({"amx_bf16"}, True),
    ],
)
def test_cpu_capability_from_flags(flags, native):
    capability = precision._cpu_capability(frozenset(flags), "AVX2")
    assert capability.native_bf16 is native and capability.device_type == "cpu"


# ----------------------------------------------------------------------------------------------------- models
@pytest.fixture
def capability(monkeypatch):
    """Set the device capability COMBO sees; forget earlier 'emulated bf16' warnings."""

    def use(value: DeviceCapability) -> None:
        monkeypatch.setattr(combo_module, "detect_capability", lambda device: value)

    monkeypatch.setattr(precision, "_warned_emulated", set())
    return use


def no_timing(self):
    raise AssertionError("the model timed its precisions where the rule needs no timing")


def test_auto_without_native_bf16_is_fp32_and_times_nothing(capability, monkeypatch, pendulum_data):
    capability(EMULATED)
    monkeypatch.setattr(COMBO, "_time_precisions", no_timing)
    model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision="auto", seed=0, **TINY_KWARGS)
    assert model.precision == "fp32" and "no native bf16" in model.precision_reason


def test_auto_model_saves_and_loads_with_the_precision_it_chose(capability, monkeypatch, pendulum_data, tmp_path):
    capability(NATIVE)
    monkeypatch.setattr(COMBO, "_time_precisions", lambda self: {"fp32": 1.0, "bf16": 0.4})
    model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision="auto", seed=0, **TINY_KWARGS)
    assert model.precision == "bf16" and "2.50 x fp32" in model.precision_reason
    model.save(tmp_path / "auto")

    # Loading keeps the choice: nothing is measured again, even where the rule would now choose otherwise.
    monkeypatch.setattr(COMBO, "_time_precisions", no_timing)
    loaded = COMBO.load(tmp_path / "auto")
    assert loaded.precision == "bf16"
    assert loaded.precision_reason == model.precision_reason


def test_explicit_bf16_without_native_bf16_warns_once(capability, pendulum_data):
    capability(EMULATED)
    with pytest.warns(UserWarning, match=r"without native bfloat16.*0\.13 x fp32"):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision="bf16", **TINY_KWARGS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second bf16 model in the same process stays silent
        model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision="bf16", **TINY_KWARGS)
    assert model.precision == "bf16"


def test_bf16_with_native_bf16_does_not_warn(capability, pendulum_data):
    capability(NATIVE)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision="bf16", **TINY_KWARGS)


def test_bad_precision_is_a_configuration_error(pendulum_data):
    with pytest.raises(ConfigurationError, match="precision must be one of"):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision="fp16", **TINY_KWARGS)


def test_the_precision_is_logged(capability, pendulum_data, tmp_path):
    capability(EMULATED)
    model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision="auto", **TINY_KWARGS)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.dump_logs()
    model.logger.close()
    with open(tmp_path / "progress.csv") as file:
        rows = list(csv.DictReader(file))
    assert rows[-1]["train/precision"] == "fp32"
