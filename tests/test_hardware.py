"""``trainer.precision: auto``: the choice on each kind of device (detection mocked), its one line,
the warning for an emulated bf16, the bench's refusal to time one, and the config check."""

from pathlib import Path

import pytest
import torch

from h3o.core import hardware
from h3o.core.hardware import Machine, choose_precision, describe_cpu, resolve_precision

AVX2 = Machine("cpu", "AMD EPYC", "AVX2", 2, 2, False, "AVX2, no AMX or AVX512-BF16, no native bf16")
AMX = Machine("cpu", "Intel(R) Xeon(R) Processor", "AVX512+AMX+AVX512-BF16", 2, 2, True, "AVX512, AMX and AVX512-BF16, native bf16")
H100 = Machine("cuda", "NVIDIA H100", "sm_90", 1, 16, True, "sm_90, native bf16")
T4 = Machine("cuda", "Tesla T4", "sm_75", 1, 8, False, "sm_75, no bf16")


@pytest.mark.parametrize("machine, expected", [(AVX2, "32-true"), (AMX, "bf16-mixed"), (H100, "bf16-mixed"), (T4, "16-mixed")])
def test_auto_follows_the_device(machine, expected):
    assert choose_precision(machine) == expected
    chosen, line = resolve_precision("auto", machine)
    assert chosen == expected
    assert line.startswith(f"precision auto -> {expected} (") and f'"{machine.name}"' in line


def test_auto_line_names_the_cpu_and_why():
    _, line = resolve_precision("auto", AVX2)
    assert line == 'precision auto -> 32-true (CPU "AMD EPYC", AVX2, no AMX or AVX512-BF16, no native bf16)'


def test_explicit_bf16_on_an_emulating_cpu_warns_and_is_kept():
    chosen, line = resolve_precision("bf16-mixed", AVX2)
    assert chosen == "bf16-mixed"
    assert line.startswith("warning:") and "emulated" in line and "trainer.precision=auto" in line and "AMD EPYC" in line
    # natively: silent; fp32 anywhere: silent
    assert resolve_precision("bf16-mixed", AMX) == ("bf16-mixed", None)
    assert resolve_precision("32-true", AVX2) == ("32-true", None)
    assert resolve_precision("bf16-mixed", H100) == ("bf16-mixed", None)


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="bf16"):
        resolve_precision("bf16", AVX2)


def _mock_cpu(monkeypatch, amx: bool, avx512_bf16: bool, level: str):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: level)
    monkeypatch.setattr(hardware, "cpu_model_name", lambda: "Test CPU")


def test_cpu_detection_reads_torchs_isa_probes(monkeypatch):
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    _mock_cpu(monkeypatch, amx=False, avx512_bf16=False, level="AVX2")
    m = describe_cpu()
    assert (m.native_bf16, m.isa, m.name) == (False, "AVX2", "Test CPU")
    assert choose_precision(m) == "32-true"
    _mock_cpu(monkeypatch, amx=True, avx512_bf16=True, level="AVX512")
    m = describe_cpu()
    assert m.native_bf16 and m.isa == "AVX512+AMX+AVX512-BF16" and choose_precision(m) == "bf16-mixed"
    _mock_cpu(monkeypatch, amx=False, avx512_bf16=True, level="AVX512")  # Cooper Lake, Zen 4
    assert describe_cpu().native_bf16
    assert describe_cpu() == describe_cpu()  # deterministic for a machine


def test_onednn_isa_cap_turns_native_bf16_off(monkeypatch):
    """ONEDNN_MAX_CPU_ISA=AVX2 makes oneDNN ignore AMX: bf16 is emulated then, and auto says so."""
    _mock_cpu(monkeypatch, amx=True, avx512_bf16=True, level="AVX512")
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    m = describe_cpu()
    assert not m.native_bf16 and "ONEDNN_MAX_CPU_ISA=AVX2" in m.bf16_note
    assert choose_precision(m) == "32-true"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "avx512_core_amx")
    assert describe_cpu().native_bf16


def test_this_machine_is_described():
    m = hardware.describe_machine("cpu")
    assert m.accelerator == "cpu" and m.name and m.cores >= 1 and m.torch_threads == torch.get_num_threads()
    assert set(m.as_dict()) == {"accelerator", "name", "isa", "cores", "torch_threads", "native_bf16", "bf16_note"}


def test_amp_of_precision():
    assert [hardware.amp_of_precision(p) for p in ("32-true", "bf16-mixed", "bf16-true", "16-mixed")] == ["none", "bf16", "bf16", "fp16"]


@pytest.mark.parametrize("machine", [AVX2, AMX])
def test_bench_never_times_an_emulated_bf16(machine):
    from h3o.bench import run as bench_run

    said = []
    amp, side, note = bench_run.bench_amp("bf16", machine, True, said.append)
    if machine.native_bf16:
        assert (amp, side, note) == ("bf16", True, None) and not said
        assert bench_run.bench_amp("auto", machine, False, said.append)[0] == "bf16"
    else:
        assert (amp, side, note) == ("none", False, "not native on this CPU")
        assert any("emulated" in s for s in said)
        assert bench_run.bench_amp("auto", machine, True, said.append) == ("none", False, "not native on this CPU")
        assert bench_run.bench_amp("none", machine, False, said.append) == ("none", False, None)


def test_config_precision_defaults_to_auto_and_rejects_a_typo():
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.core.structured import ConfigError

    assert to_object(load_config()).trainer.precision == "auto"
    assert to_object(load_config([str(Path(__file__).resolve().parents[1] / "conf" / "synthetic.yaml")])).trainer.precision == "auto"
    with pytest.raises(ConfigError, match=r"trainer\.precision='bf16'"):
        load_config(overrides=["trainer.precision=bf16"])


def test_by_precision_sizes_the_recipe_for_the_machine_and_overrides_win(monkeypatch, tmp_path):
    """``trainer.by_precision``: merged over the files when auto resolves to its key, never over a
    command-line override, never under an explicit precision."""
    from h3o.config import load as config
    from h3o.config.load import load_config
    from h3o.config.schema import to_object

    conf = tmp_path / "c.yaml"
    conf.write_text("trainer:\n  max_epochs: 16\n  check_val_every_n_epoch: 16\n  precision: auto\n"
                    "  by_precision:\n    32-true: {max_epochs: 5, check_val_every_n_epoch: 5}\n")
    monkeypatch.setattr(config, "describe_machine", lambda accelerator: AVX2)
    tc = to_object(load_config([str(conf)])).trainer
    assert (tc.max_epochs, tc.check_val_every_n_epoch) == (5, 5)
    tc = to_object(load_config([str(conf)], ["trainer.max_epochs=8"])).trainer
    assert (tc.max_epochs, tc.check_val_every_n_epoch) == (8, 5)
    tc = to_object(load_config([str(conf)], ["trainer.precision=32-true"])).trainer
    assert tc.max_epochs == 16  # an explicit precision takes the files' recipe
    monkeypatch.setattr(config, "describe_machine", lambda accelerator: AMX)
    assert to_object(load_config([str(conf)])).trainer.max_epochs == 16  # bf16-mixed has no entry
    # another machine's recipe, planned here: auto_precision stands in for what auto resolves to
    assert to_object(load_config([str(conf)], auto_precision="32-true")).trainer.max_epochs == 5
    monkeypatch.setattr(config, "describe_machine", lambda accelerator: AVX2)
    tc = to_object(load_config([str(conf)], auto_precision="bf16-mixed")).trainer
    assert (tc.max_epochs, tc.precision) == (16, "auto")


def test_by_precision_keys_are_checked(monkeypatch):
    """On every machine, whichever precision auto picks there."""
    from h3o.config import load as config
    from h3o.config.load import load_config
    from h3o.core.structured import ConfigError

    with pytest.raises(ConfigError, match=r"trainer\.by_precision: 'fp32' is not a precision"):
        load_config(overrides=["trainer.by_precision={fp32: {max_epochs: 1}}"])
    with pytest.raises(ConfigError, match=r"trainer\.by_precision\.32-true: \['epochs'\] are not trainer settings"):
        load_config(overrides=["trainer.precision=32-true", "trainer.by_precision={32-true: {epochs: 1}}"])
    monkeypatch.setattr(config, "describe_machine", lambda accelerator: AMX)
    with pytest.raises(ConfigError, match=r"trainer\.by_precision\.32-true: \['epochs'\] are not trainer settings"):
        load_config(overrides=["trainer.by_precision={32-true: {epochs: 1}}"])
    monkeypatch.setattr(config, "describe_machine", lambda accelerator: AVX2)  # merged there: OmegaConf names the key
    with pytest.raises(ConfigError, match=r"'epochs' not in 'TrainerConfig'"):
        load_config(overrides=["trainer.by_precision={32-true: {epochs: 1}}"])
