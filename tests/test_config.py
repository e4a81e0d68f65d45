"""Bad vehicle files: one clear message naming the file, the key and the problem; exit 2; no traceback."""
import subprocess
import sys
from pathlib import Path

import pytest

from offboard.config import ConfigError, load_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

GOOD = """\
[vehicle]
mass = 2.0
inertia = [0.0217, 0.0217, 0.040]
arm_length = 0.25
torque_coefficient = 0.016
max_rotor_thrust = 8.0
geometry = "x"
"""

BAD = {
    "missing key": (GOOD.replace("mass = 2.0\n", ""), "vehicle.mass", "missing"),
    "unknown key": (GOOD + "colour = 'red'\n", "vehicle.colour", "unknown key"),
    "wrong type": (GOOD.replace("mass = 2.0", 'mass = "heavy"'), "vehicle.mass", "must be a number"),
    "negative mass": (GOOD.replace("mass = 2.0", "mass = -1.0"), "vehicle.mass", "must be > 0"),
    "inertia not positive": (GOOD.replace("0.0217, 0.0217", "0.0217, 0.0"), "vehicle.inertia", "> 0"),
    "inertia wrong length": (GOOD.replace("[0.0217, 0.0217, 0.040]", "[0.02, 0.02]"), "vehicle.inertia",
                             "3 entries"),
    "cannot hover": (GOOD.replace("max_rotor_thrust = 8.0", "max_rotor_thrust = 4.0"),
                     "vehicle.max_rotor_thrust", "too small to hover"),
    "bad geometry": (GOOD.replace('"x"', '"hexa"'), "vehicle.geometry", "must be one of"),
    "custom without rotors": (GOOD.replace('"x"', '"custom"'), "vehicle.rotors", "missing"),
    "unknown table": (GOOD + "[wings]\nspan = 1\n", "wings", "unknown table"),
    "missing vehicle": ("[controller]\ndesign = 'lqr'\n", "vehicle", "missing"),
    "bad design": (GOOD + "[controller]\ndesign = 'pid'\n", "controller.design", "must be one of"),
    "rate too high": (GOOD + "[controller]\nrate_hz = 5000.0\n", "controller.rate_hz", "must be in"),
    "bad pole spec": (GOOD + "[controller.poles]\nroll = { zeta = 0.7 }\n", "controller.poles.roll.wn",
                      "missing"),
    "unknown loop": (GOOD + "[controller.poles]\nrol = { zeta = 0.7, wn = 5.0 }\n", "controller.poles.rol",
                     "unknown key"),
    "unknown bryson state": (GOOD + "[controller.lqr]\nmax_state = { w = 1.0 }\n",
                             "controller.lqr.max_state.w", "unknown key"),
    "negative bryson limit": (GOOD + "[controller.lqr]\nmax_state = { x = -1.0 }\n",
                              "controller.lqr.max_state.x", "must be > 0"),
    "thrust limits crossed": (GOOD + "[controller.limits]\nmin_thrust_frac = 0.9\nmax_thrust_frac = 0.5\n",
                              "controller.limits.min_thrust_frac", "below"),
    "not toml": ("[vehicle\nmass = 1\n", "", "not valid TOML"),
    "nan": (GOOD.replace("mass = 2.0", "mass = nan"), "vehicle.mass", "finite"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_message(tmp_path, case):
    text, key, problem = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert e.value.key == key
    assert problem in e.value.problem
    assert str(path) in str(e.value)


def test_missing_file():
    with pytest.raises(ConfigError, match="no such file"):
        load_config("/nonexistent/vehicle.toml")


def test_shipped_configs_load():
    for name in ("seed.toml", "x500.toml", "sih_quadx.toml"):
        cfg = load_config(CONFIGS / name)
        assert cfg.vehicle.mass_kg > 0


@pytest.mark.parametrize("case", ["negative mass", "unknown key", "not toml"])
def test_cli_exit_2_without_traceback(tmp_path, case):
    text, key, problem = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    p = subprocess.run([sys.executable, "-m", "offboard", "tune", "--config", str(path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and key in lines[0] and problem in lines[0]


# Python 3.10 has no tomllib: the loader must take the same parser from tomli. Run in a fresh
# interpreter in which importing tomllib fails as it does on 3.10 (a None entry in sys.modules).
NO_TOMLLIB = r"""
import sys
sys.modules["tomllib"] = None
from offboard.config import ConfigError, load_config, read_toml
import offboard.config as config
assert config.tomllib.__name__ == "tomli", config.tomllib
cfg = load_config(sys.argv[1])
print(cfg.vehicle.mass_kg)
try:
    load_config(sys.argv[2])
except ConfigError as e:
    print("ConfigError", e.key, e.problem.split(":")[0])
"""


def test_config_loads_without_tomllib_as_on_python_3_10(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nmass = 1\n")
    p = subprocess.run([sys.executable, "-c", NO_TOMLLIB, str(CONFIGS / "x500.toml"), str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    mass, refusal = p.stdout.strip().splitlines()
    assert float(mass) == load_config(CONFIGS / "x500.toml").vehicle.mass_kg
    assert refusal == "ConfigError  not valid TOML"
