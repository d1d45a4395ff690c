"""Property-based fuzzing of the user inputs: waveform specs, parameter files, CLI arguments.

Every input either gives a correct result or is refused with a one-line message naming the
problem (``ValueError`` from the library, ``dea-twin CMD: error: ...`` and exit status 2 from
the command line) -- never a traceback.

Hypothesis runs derandomized (a fixed seed) with a bounded number of examples, so the suite
is deterministic. ``DEA_TWIN_FUZZ=nightly`` multiplies every example count by 20
(``DEA_TWIN_FUZZ_SCALE=N`` by N) for a long run; see msgs_doc/reliability.md.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import re

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support.fuzzing import fuzz

from dea_twin.config import resolve
from dea_twin.model import ParameterError
from dea_twin.signals import KINDS, Waveform, WaveformError, parse_waveform


def one_line(msg: str) -> None:
    assert msg and "\n" not in msg.strip() and "Traceback" not in msg, msg


# --- waveform grammar -----------------------------------------------------------------------
NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-1e4, 1e4).map(lambda x: f"{x:g}"),
    st.integers(-10**30, 10**30).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e308", "-1e308", "1e-320", "0", "-0", "", " ",
                     "1_000", "0x10", "1e", "--1", "١", "½", "True", "1,5", "1=2"]),
    st.text(max_size=8),
)
KEYS = st.one_of(st.sampled_from(sorted({k for _, keys in KINDS.values() for k, _ in keys})),
                 st.text(max_size=6))
ITEMS = st.lists(st.tuples(KEYS, st.sampled_from(["=", "", "==", " = "]), NUMBERS), max_size=7)
KIND = st.one_of(st.sampled_from([k for k in KINDS if k != "csv"]),
                 st.sampled_from(["SINE", " step ", "csv", "", "sin", "constant:"]),
                 st.text(max_size=6))


@st.composite
def specs(draw):
    if draw(st.integers(0, 9)) == 0:
        return draw(st.text(max_size=40))
    kind = draw(KIND)
    items = draw(ITEMS)
    body = ",".join(f"{k}{eq}{v}" for k, eq, v in items)
    return f"{kind}:{body}" if draw(st.booleans()) or body else kind


def _check_waveform(w: Waveform) -> None:
    lo, hi = w.bounds()
    assert math.isfinite(lo) and math.isfinite(hi) and lo <= hi
    again = parse_waveform(w.spec)                 # the canonical spec parses back
    assert again.values == w.values and again.kind == w.kind
    for t in (0.0, 0.37, 12.5):
        u = w(t)
        assert math.isfinite(u), (w.spec, t, u)
    try:
        bps = w.breakpoints(0.0, 1.0)
    except WaveformError as exc:   # too many edges: a clear refusal is allowed
        one_line(str(exc))
    else:
        assert bps == sorted(bps) and all(0.0 < b < 1.0 for b in bps)
    if w.period_s is not None:
        assert w.period_s > 0


@fuzz(400)
@given(specs())
def test_fuzz_waveform_spec_is_parsed_or_refused_in_one_line(spec):
    try:
        w = parse_waveform(spec)
    except WaveformError as exc:
        one_line(str(exc))
        return
    _check_waveform(w)


@fuzz(100)
@given(st.binary(max_size=200), st.sampled_from(["t,U\n", "", "# c\n"]))
def test_fuzz_csv_waveform_file(tmp_path_factory, body, head):
    path = tmp_path_factory.mktemp("csvw") / "w.csv"
    path.write_bytes(head.encode() + body)
    try:
        w = parse_waveform(f"csv:path={path}")
    except WaveformError as exc:
        one_line(str(exc))
        return
    _check_waveform(w)


@pytest.mark.parametrize("spec,text", [
    ("sine:amplitude=1e308,offset=1e308,freq=1", "overflows"),
    ("csv:path=\x00", "cannot read `path`"),
])
def test_waveform_regressions(spec, text):
    with pytest.raises(WaveformError, match=text):
        parse_waveform(spec)


def test_non_utf8_csv_waveform_names_the_file(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_bytes(b"t,U\n0,\xff\xfe\n")
    with pytest.raises(WaveformError, match="not UTF-8"):
        parse_waveform(f"csv:path={p}")


# --- parameter files ------------------------------------------------------------------------
PARAM_NAMES = ["side_length_m", "thickness_m", "density_kg_m3", "permittivity_F_m", "mu_alpha_Pa",
               "J_alpha", "J_beta", "lambda0", "eta_alpha_Ns_m", "electrostatic_factor",
               "mu_beta_Pa", "tau_beta_s", "eta_beta_Ns_m", "xi0"]
SCALARS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e-300, 1e300, 1e308, 5e-324, 3.0, 1.5, 0.01, 1e-3, 1e5]),
    st.integers(-10**20, 10**20), st.booleans(), st.text(max_size=5), st.none())
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=4), inner, max_size=3)),
    max_leaves=8)
PARAMS = st.dictionaries(st.one_of(st.sampled_from(PARAM_NAMES), st.text(max_size=6)), VALUES,
                         max_size=6)
TOP = st.fixed_dictionaries({}, optional={
    "base": st.one_of(st.sampled_from(["vhb4910", "seed-paper-trends", "nope"]), VALUES),
    "params": st.one_of(PARAMS, VALUES),
    "recommended_dt_s": st.one_of(st.sampled_from([1e-4, 1e-5, 0.0, -1.0, 1.0]), SCALARS),
    "preset": st.one_of(st.sampled_from(["vhb4910"]), VALUES),
    "description": SCALARS,
    "extra": SCALARS,
})


def _toml_value(v, depth=0):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else
                                            "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').encode(
            "unicode_escape").decode().replace("\\\\u", "\\u") + '"'
    if v is None:
        return '""'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x, depth + 1) for x in v) + "]"
    return "{" + ", ".join(f'"{k}" = {_toml_value(x, depth + 1)}' for k, x in v.items()
                           if isinstance(k, str)) + "}"


def _to_toml(d: dict) -> str:
    return "\n".join(f'"{k}" = {_toml_value(v)}' for k, v in d.items()) + "\n"


CORRUPT = st.sampled_from([b"", b"\xff\xfe\x00", b"[params\n", b": : :", b"\x00" * 4,
                           b"[[[[" * 50, b"a = " + b"[" * 3000 + b"]" * 3000,
                           b"params: " + b"[" * 3000 + b"]" * 3000, b"- 1\n- 2\n", b"42",
                           b"base: &a [*a]\n", b"params: {1: 2}\n", b"params:\n  ? [1]\n  : 2\n"])


@st.composite
def param_files(draw):
    fmt = draw(st.sampled_from(["toml", "yaml", "yml"]))
    if draw(st.integers(0, 4)) == 0:
        data = draw(CORRUPT) + draw(st.binary(max_size=20))
    else:
        import yaml
        top = draw(TOP)
        if fmt == "toml":
            data = _to_toml(top).encode()
        else:
            data = yaml.safe_dump(top, allow_unicode=True).encode()
        if draw(st.integers(0, 5)) == 0:   # flip a byte
            i = draw(st.integers(0, max(0, len(data) - 1)))
            if data:
                data = data[:i] + bytes([data[i] ^ draw(st.integers(1, 255))]) + data[i + 1:]
    return fmt, data


@fuzz(300)
@given(param_files(), st.sampled_from([None, "vhb4910", "seed-paper-trends"]))
def test_fuzz_parameter_file_is_resolved_or_refused_in_one_line(tmp_path_factory, f, preset):
    fmt, data = f
    path = tmp_path_factory.mktemp("pf") / f"p.{fmt}"
    path.write_bytes(data)
    try:
        rp = resolve(preset, path)
    except ParameterError as exc:
        one_line(str(exc))
        return
    assert rp.recommended_dt_s > 0 and math.isfinite(rp.recommended_dt_s)
    d = rp.params.derived()
    assert all(math.isfinite(x) for v in d.values() for x in (v if isinstance(v, list) else [v]))


def _cli(argv) -> tuple[int, str]:
    """Run ``dea_twin.cli.main(argv)`` in this process: (exit status, stderr)."""
    from dea_twin.cli import main
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main(list(argv))
        except SystemExit as exc:   # argparse: status 2 (0 for --help)
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, err.getvalue()


def _check_cli(argv, ok=(0,)):
    rc, err = _cli(argv)
    assert "Traceback" not in err, err
    if rc == 2:
        errors = [ln for ln in err.splitlines() if ": error: " in ln]
        assert len(errors) == 1 and errors[0].startswith("dea-twin"), err
    else:
        assert rc in ok, (argv, rc, err)
    return rc, err


@fuzz(150)
@given(param_files(), st.sampled_from([None, "vhb4910", "nope"]),
       st.sampled_from([None, "4000", "0", "1e308", "nan", "-5", "x"]), st.booleans())
def test_fuzz_params_command(tmp_path_factory, f, preset, u_max, as_json):
    fmt, data = f
    path = tmp_path_factory.mktemp("pc") / f"p.{fmt}"
    path.write_bytes(data)
    argv = ["params", "--params", str(path)]
    if preset:
        argv += ["--preset", preset]
    if u_max is not None:
        argv += ["--u-max", u_max]
    if as_json:
        argv.append("--json")
    _check_cli(argv)


@pytest.mark.parametrize("body,text", [
    (b"base: vhb4910\nparams:\n  1: 2\n", "keys must be strings"),
    (b"params: " + b"[" * 3000 + b"]" * 3000, "nested too deeply"),
    (b"base = 'vhb4910'\n[params]\nmu_alpha_Pa = 1e308\n", "derived `sigma_Pa`"),
    (b"base = 'vhb4910'\n[params]\nside_length_m = 1e300\n", "derived `mass_factor_kg_m`"),
    (b"base = 'vhb4910'\n[params]\neta_alpha_Ns_m = 1e308\nthickness_m = 1e-10\n", "derived"),
    (b"base = 'vhb4910'\n[params]\nmu_alpha_Pa = '\xff'\n", "not UTF-8"),
    (b"base: vhb4910\nparams:\n  thickness_m: 1e-3\n", "YAML reads 1e-3 as text"),
    (b'"descripti\\n" = ""\n', "unknown top-level key `descripti\\n`"),   # found by the x10 run
    (b'base = "vhb4910"\n[params]\n"mu\\talpha" = 1\n', "unknown parameter `mu\\talpha`"),
])
def test_parameter_file_regressions(tmp_path, body, text):
    p = tmp_path / ("p.yaml" if body.startswith((b"base:", b"params:")) else "p.toml")
    p.write_bytes(body)
    with pytest.raises(ParameterError, match=re.escape(text)):
        resolve(None, p)
    rc, err = _check_cli(["params", "--params", str(p)])
    assert rc == 2 and text.split("`")[0] in err


# --- CLI arguments --------------------------------------------------------------------------
TOKENS = st.one_of(
    st.sampled_from(["--json", "--help", "-h", "--preset", "vhb4910", "--params", "--duration",
                     "--dt", "--sample-period", "--solver", "fixed", "reference", "--out",
                     "--waveform", "--u-max", "--stretch", "--freqs", "--amplitudes", "--offset",
                     "--workers", "--repeats", "--sim-seconds", "--no-c", "--tolerance",
                     "--against", "twin", "--rate-tolerance", "--rate", "--topic", "--to",
                     "--wait", "--reliability", "best_effort", "--ros-args", "-p", "-r",
                     "--max-messages", "-o", "--save", "--period", "--t-ref", "--no-period",
                     "--namespace", "--trail", "--frame-rate", "--max-points", "--grpc-port",
                     "--target", "--row-period", "--lead-in", "--transition", "--detail",
                     "nan", "inf", "-inf", "-1", "0", "1e308", "1e-300", "0.001", "3.5", "x",
                     "", "--", "-", "=", "--preset=", "--duration=0.01"]),
    st.text(max_size=6))
# subcommands that run offline and fast enough to be run for real in this process
SAFE = {"params": [], "presets": [], "statics": [], "bag": ["info"], "replay": [],
        "simulate": []}
# subcommands that would start ROS nodes, long runs or servers: their argument parsing only
PARSE_ONLY = ["node", "drive", "demo", "record", "play", "sweep", "map", "bench", "view",
              "fit", "tensile", "screenshot", "estimate", "plan", "control",
              "bag recover", "simulate", "warmup"]


def _bound_simulate(argv: list[str]) -> list[str] | None:
    """Keep a fuzzed simulate run short: duration/dt/sample-period given explicitly, small."""
    out = [a for a in argv if not a.startswith(("--duration", "--dt", "--sample-period"))]
    return out + ["--duration", "0.02", "--dt", "1e-4", "--sample-period", "0.01", "--out",
                  os.devnull]


@fuzz(200)
@given(st.sampled_from(sorted(SAFE)), st.lists(TOKENS, max_size=6),
       st.sampled_from(["bags/step_3kv.mcap", "README.md", "/nonexistent.mcap", "bags"]))
def test_fuzz_offline_commands_exit_0_or_2(cmd, tokens, bag):
    argv = cmd.split() + SAFE[cmd] + ([bag] if cmd in ("bag", "replay") else []) + tokens
    argv = [a for a in argv if a not in ("--out", "-o", "--save")]   # never write in the repo
    if cmd == "simulate":
        argv = _bound_simulate(argv)
    if cmd == "replay" and "--against" in argv:
        return   # the scipy reference replay is seconds per run; covered by test_bag
    _check_cli(argv, ok=(0, 1))   # replay: 1 = mismatch (README.md is no bag; 2 expected)


@fuzz(200)
@given(st.sampled_from(PARSE_ONLY), st.lists(TOKENS, max_size=8))
def test_fuzz_argument_parsing_of_every_subcommand(cmd, tokens):
    from dea_twin.cli import build_parser
    parser = build_parser()
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            parser.parse_args(cmd.split() + tokens)
        except SystemExit as exc:
            assert exc.code in (0, 2), exc.code
            if exc.code == 2:
                assert err.getvalue().count(": error: ") == 1, err.getvalue()


def test_subcommands_are_all_covered():
    """A new subcommand must be added to SAFE or PARSE_ONLY above."""
    import argparse

    from dea_twin.cli import build_parser
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    covered = set(SAFE) | {c.split()[0] for c in PARSE_ONLY}
    assert set(sub.choices) <= covered, sorted(set(sub.choices) - covered)
