"""Shared fixtures: presets, the paper's excitation, and set-ups that several modules use."""
import os

# as the `dea-twin` command does (dea_twin/cli.py): OpenBLAS's threads only spin on the small
# matrices of the fits, taking the other worker's core; set before numpy is loaded
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest  # noqa: E402

from dea_twin.config import load_preset
from dea_twin.signals import parse_waveform


@pytest.fixture(scope="session")
def vhb():
    return load_preset("vhb4910")


@pytest.fixture(scope="session")
def seed():
    return load_preset("seed-paper-trends")


@pytest.fixture(scope="session")
def paper_sine():
    return parse_waveform("sine:offset=2000,amplitude=2000,freq=0.1")


@pytest.fixture(scope="session")
def foxglove_js(tmp_path_factory):
    """Foxglove's readers and client, installed once per session (skipped without Node.js:
    an external tool, not a dependency of the package)."""
    from support import foxglove_js as js
    why = js.missing_tools()
    if why:
        pytest.skip(why)
    return js.install(tmp_path_factory.mktemp("foxglove_js"))


@pytest.fixture(scope="session")
def lifecycle_recording(tmp_path_factory):
    """``(bag, watch)`` of the lifecycle scenario recorded once, with ``/clock``."""
    from support.inproc import run_lifecycle_session
    return run_lifecycle_session(tmp_path_factory.mktemp("seg"), publish_clock=True)


def pytest_sessionstart(session):
    """Before parallel workers start: compile the kernels that are not cached yet, side by side."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from support import warm_kernels
    from support.compiled import NUMBA_OFF

    cfg = session.config
    if NUMBA_OFF or hasattr(cfg, "workerinput") or not getattr(cfg.option, "numprocesses", None):
        return   # a worker, or a run in one process: kernels compile on first use
    todo = [w for w in warm_kernels.SOURCES if not warm_kernels.is_cached(w)]
    here = Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(here.parent), str(here)]))
    procs = [subprocess.Popen([sys.executable, "-m", "support.warm_kernels", w], cwd=here, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for w in todo]
    for w, p in zip(todo, procs):
        out, _ = p.communicate(timeout=900)
        assert p.returncode == 0, f"compiling the {w} kernel failed:\n{out[-3000:]}"


#: The modules that take longest (scipy reference runs, README's commands, bank graphs),
#: started first so that the two workers finish together instead of one waiting on the last
#: long module. Only the order changes; a module's own tests keep theirs.
LONG_MODULES = ("test_readme_commands", "test_integrate", "test_node_bank_processes",
                "test_bag_bank", "test_analysis", "test_node_observer", "test_bag_samples",
                "test_simulate_cli", "test_observer", "test_fit", "test_bag_ros", "test_fuzz_bags",
                "test_fuzz_inputs", "test_node")


#: Tests that take more than a few seconds without a ROS graph (scipy reference runs, long
#: simulations, README's commands as processes, the larger fuzz and fit runs): marked
#: ``slow`` here, in one place, for the inner loop ``-m "not ros and not slow"``.
SLOW = ("test_readme_commands.py::test_offline_command_runs_as_written",
        "test_integrate.py::test_fixed_step_matches_reference",
        "test_integrate.py::test_convergence_order_is_five",
        "test_integrate.py::test_held_square_wave_against_reference_split_at_edges",
        "test_integrate.py::test_unrolled_kernel_matches_generic_loop",
        "test_analysis.py::test_shooting_equals_long_brute_force_run_at_0p1_hz",
        "test_analysis.py::test_sweep_metrics_agree_with_scipy_reference",
        "test_analysis.py::test_extrapolated_settle_time_is_close_to_measured",
        "test_analysis.py::test_dask_local_cluster_equals_local_path",
        "test_analysis.py::test_sweep_cli_json_csv_schema",
        "test_bag_samples.py::test_sample_bag_matches_the_reference",
        "test_simulate_cli.py::test_params_flags_an_unstable_recommended_dt_and_simulate_follows_the_bound",
        "test_simulate_cli.py::test_simulate_csv_format",
        "test_simulate_cli.py::test_params_refuses_a_u_max_without_a_step_in_one_line",
        "test_fit.py::test_synthetic_tensile_truth_is_recovered_within_the_reported_errors",
        "test_fit.py::test_fit_command_outputs_round_trip_into_simulate_and_the_node_loader",
        "test_observer.py::test_converges_on_a_mismatched_plant",
        "test_observer.py::test_false_alarm_rate_without_mismatch",
        "test_observer.py::test_offline_estimate_is_the_live_computation",
        "test_observer.py::test_tracks_a_twenty_percent_step_in_mu_alpha",
        "test_observer.py::test_mismatch_turns_error_without_tracking",
        "test_fuzz_inputs.py::test_parameter_file_regressions",
        "test_fuzz_inputs.py::test_fuzz_params_command",
        "test_fuzz_inputs.py::test_fuzz_offline_commands_exit_0_or_2",
        "test_fuzz_bags.py::test_fuzz_duplicated_and_missing_records",
        "test_fuzz_bags.py::test_fuzz_wrong_schema_and_payload_on_twin_topics",
        "test_config_bank.py::test_params_prints_the_table_of_all_actuators",
        "test_bag.py::test_flood_of_applied_inputs_loses_none",
        "test_bag.py::test_signals_while_recording",
        "test_model.py::test_relaxed_equilibrium_continuation_costs_log_u",
        "test_viz_bank.py::test_view_errors_for_a_bad_actuator",
        "test_bag_bank.py::test_against_the_reference_names_the_worst_actuator",
        # whole modules: command-line processes, Node.js, fits, filters over long runs
        "test_simulate_cli.py", "test_foxglove.py", "test_fuzz_inputs.py", "test_fuzz_bags.py",
        "test_fit.py", "test_tensile.py", "test_observer.py", "test_layering.py",
        "test_output_folders.py",
        "test_soak.py", "test_faults_slow.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONG_MODULES)}
    items.sort(key=lambda it: rank.get(it.module.__name__.rpartition(".")[2], len(rank)))
    for it in items:
        rel = it.nodeid.split("tests/", 1)[-1]
        if rel.startswith(SLOW):
            it.add_marker(pytest.mark.slow)
