"""Per-actuator parameters: ``[actuators.<name>]`` tables on top of the base set."""
import json
import subprocess
import sys

import pytest

from dea_twin.config import resolve, resolve_bank
from dea_twin.model import ParameterError

BANK = """base = "vhb4910"
[params]
eta_alpha_Ns_m = 1.5
[actuators.left]
mu_alpha_Pa = 16000.0
[actuators.right]
tau_beta_s = [0.5, 5.0, 50.0]
"""


@pytest.fixture
def bank_file(tmp_path):
    f = tmp_path / "bank.toml"
    f.write_text(BANK)
    return f


def test_each_actuator_is_the_base_set_plus_its_table(bank_file):
    b = resolve_bank(None, bank_file)
    assert b.names == ("left", "right")
    base = resolve(None, bank_file).params
    assert b.base.params == base and base.eta_alpha_Ns_m == 1.5
    left, right = (a.params for a in b.actuators)
    assert left == base.replace(mu_alpha_Pa=16000.0)
    assert right == base.replace(tau_beta_s=[0.5, 5.0, 50.0])
    assert left.eta_alpha_Ns_m == right.eta_alpha_Ns_m == 1.5


def test_names_give_order_and_untabled_actuators_take_the_base(bank_file):
    b = resolve_bank(None, bank_file, ["right", "middle", "left"])
    assert b.names == ("right", "middle", "left")
    assert b.actuators[1].params == b.base.params
    assert b.actuators[0].params.tau_beta_s == (0.5, 5.0, 50.0)


def test_without_tables_the_bank_is_one_unnamed_actuator(tmp_path):
    assert resolve_bank().names == () and len(resolve_bank().actuators) == 1
    b = resolve_bank(None, None, ["a", "b"])
    assert b.names == ("a", "b") and b.actuators[0].params == b.actuators[1].params


@pytest.mark.parametrize("extra,names,match", [
    ("[actuators.bad]\nmu_alpha_Pa = -1\n", None, r"actuator `bad` in .*: `mu_alpha_Pa` must be positive"),
    ("[actuators.lft]\nJ_beta = 200.0\n", ["left", "right"], r"`actuators.lft` .* not one of the actuators \[left, right\]; did you mean `left`"),
    ("[actuators.x]\nnot_a_param = 1\n", None, r"actuator `x` .*unknown parameter `not_a_param`"),
    ("[actuators.\"1st\"]\nJ_beta = 200.0\n", None, r"actuator name '1st' .* must start with a letter"),
    ("", ["left", "left"], "given more than once"),
])
def test_errors_name_the_actuator_and_the_field(tmp_path, extra, names, match):
    f = tmp_path / "b.toml"
    f.write_text(BANK + extra)
    with pytest.raises(ParameterError, match=match):
        resolve_bank(None, f, names)


def test_params_prints_the_table_of_all_actuators(bank_file):
    r = subprocess.run([sys.executable, "-m", "dea_twin", "params", "--params", str(bank_file)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "2 actuators: left, right" in r.stdout
    row = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("mu_alpha_Pa"))
    assert row.split()[1:] == ["15360", "16000*", "15360"]
    js = json.loads(subprocess.run([sys.executable, "-m", "dea_twin", "params", "--params",
                                    str(bank_file), "--json"], capture_output=True,
                                   text=True).stdout)
    assert js["actuators"]["right"]["params"]["tau_beta_s"] == [0.5, 5.0, 50.0]
    bad = bank_file.with_name("bad.toml")
    bad.write_text(BANK + "[actuators.bad]\nmu_alpha_Pa = -1\n")
    r = subprocess.run([sys.executable, "-m", "dea_twin", "params", "--params", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "actuator `bad`" in r.stderr and "Traceback" not in r.stderr
