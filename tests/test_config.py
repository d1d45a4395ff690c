"""Presets as data and user parameter files (TOML and YAML)."""
import pytest

from dea_twin.config import load_params_file, load_preset, preset_names, resolve
from dea_twin.model import ParameterError


def test_presets_shipped():
    assert preset_names() == ["seed-paper-trends", "vhb4910"]
    assert load_preset("vhb4910").recommended_dt_s == 1e-4
    assert load_preset("seed-paper-trends").recommended_dt_s == 1e-5
    assert resolve().preset == "vhb4910"


def test_presets_command_marks_the_default(capsys):
    from dea_twin.cli import main
    assert main(["presets"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == preset_names()
    assert [ln for ln in lines if "(default)" in ln] == [
        next(ln for ln in lines if ln.startswith(resolve().preset + " "))]


def test_seed_preset_differs_only_where_documented():
    a = load_preset("vhb4910").params.to_mapping()
    b = load_preset("seed-paper-trends").params.to_mapping()
    diff = {k for k in a if a[k] != b[k]}
    assert diff == {"tau_beta_s", "eta_alpha_Ns_m"}
    assert b["tau_beta_s"] == pytest.approx([x * 0.05 for x in a["tau_beta_s"]])
    assert b["eta_alpha_Ns_m"] == 10 * a["eta_alpha_Ns_m"]


def test_unknown_preset():
    with pytest.raises(ParameterError, match="unknown preset 'vhb'; available presets"):
        load_preset("vhb")


def test_toml_override(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('base = "vhb4910"\n[params]\neta_alpha_Ns_m = 2.5\n')
    rp = load_params_file(f)
    assert rp.params.eta_alpha_Ns_m == 2.5
    assert rp.preset == "vhb4910" and rp.recommended_dt_s == 1e-4
    assert rp.params.mu_alpha_Pa == 15360.0


def test_yaml_on_top_of_flag_preset(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("params:\n  tau_beta_s: [0.1, 1.0, 10.0]\nrecommended_dt_s: 5.0e-5\n")
    rp = resolve("seed-paper-trends", f)
    assert rp.params.tau_beta_s == (0.1, 1.0, 10.0)
    assert rp.params.eta_alpha_Ns_m == 10.0
    assert rp.recommended_dt_s == 5e-5


def test_complete_file_without_base(tmp_path):
    m = load_preset("vhb4910").params.to_mapping()
    lines = ["recommended_dt_s = 1e-4", "[params]"]
    for k, v in m.items():
        lines.append(f"{k} = {v!r}")
    f = tmp_path / "full.toml"
    f.write_text("\n".join(lines) + "\n")
    rp = load_params_file(f)
    assert rp.params == load_preset("vhb4910").params
    assert rp.preset is None


@pytest.mark.parametrize("text,match", [
    ("[params\nx=1", "cannot parse parameter file"),
    ('base = "vhb4910"\n[params]\nmu_alpha = 1.0\n', "unknown parameter `mu_alpha`"),
    ('base = "vhb4910"\ncolour = 3\n', "unknown top-level key `colour`"),
    ('base = "vhb4910"\n[params]\nJ_alpha = 12.0\n', "`J_alpha` = 12.0 is too small"),
    ('[params]\nmu_alpha_Pa = 1.0\n', "missing parameter"),
    ('base = "nope"\n', "unknown preset 'nope'"),
    ('base = "vhb4910"\nrecommended_dt_s = -1\n', "`recommended_dt_s`.*positive"),
])
def test_malformed_files(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ParameterError, match=match):
        load_params_file(f)


def test_file_errors(tmp_path):
    with pytest.raises(ParameterError, match="must end in .toml, .yaml or .yml"):
        load_params_file(tmp_path / "p.json")
    with pytest.raises(ParameterError, match="cannot read parameter file"):
        load_params_file(tmp_path / "missing.toml")
    f = tmp_path / "list.yaml"
    f.write_text("- 1\n- 2\n")
    with pytest.raises(ParameterError, match="must hold a mapping"):
        load_params_file(f)
    f = tmp_path / "conf.toml"
    f.write_text('base = "vhb4910"\n')
    with pytest.raises(ParameterError, match="builds on preset 'vhb4910' but --preset"):
        resolve("seed-paper-trends", f)
