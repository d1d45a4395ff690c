"""What a fit leaves behind: ``fitted.toml``, ``report.json``, the summary table and plots."""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from typing import Callable, Sequence

import numpy as np

from ..integrate import default_dt
from . import tensile as T
from .data import TENSILE, Dataset

__all__ = ["report_dict", "format_summary", "write_fitted_toml", "write_plots", "file_rows",
           "format_value", "plot_overview", "OUTPUT_NAMES", "publish_outputs"]

#: Every file that ``dea-twin fit`` may write into its ``--out`` folder. One run's files
#: form a set: :func:`publish_outputs` replaces the whole set, or leaves the folder as it was.
OUTPUT_NAMES = ("fitted.toml", "fitted_film.toml", "fitted_isotropic.toml", "report.json",
                "fit_files.png", "residuals.png", "correlations.png", "overview.png")


def publish_outputs(out_dir: str, produce: Callable[[str], Sequence[str]]) -> list[str]:
    """Write one set of outputs into `out_dir` all at once.

    `produce(tmp)` writes its files into a fresh folder `tmp` inside `out_dir` and returns
    their names. Only when it has returned are they renamed into `out_dir` (a rename within
    one file system, so no file is ever seen half written), and the files of
    :data:`OUTPUT_NAMES` that this set does not have are removed, so the folder never mixes
    two runs. If `produce` raises, `out_dir` is left as it was. Returns the names, in order.
    """
    tmp = tempfile.mkdtemp(prefix=".dea-twin-fit-", dir=out_dir)
    try:
        names = list(produce(tmp))
        for n in names:
            os.replace(os.path.join(tmp, n), os.path.join(out_dir, n))
        for n in OUTPUT_NAMES:
            if n not in names and os.path.lexists(os.path.join(out_dir, n)):
                os.remove(os.path.join(out_dir, n))
        return names
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def format_value(x: float, se: float) -> str:
    """`x` with as many significant digits as its standard error `se` supports (one or two
    beyond the first digit of `se`), or 2 when `se` is not finite."""
    if not math.isfinite(x):
        return str(x)
    if x == 0:
        return "0"
    if not (math.isfinite(se) and se > 0):
        return f"{x:.2g}"
    digits = min(max(int(math.floor(math.log10(abs(x) / se))) + 2, 2), 8)
    exp = int(math.floor(math.log10(abs(x))))
    if -3 <= exp < 7:
        dec = digits - 1 - exp
        if dec >= 0:
            return f"{x:.{dec}f}"
        return f"{round(x, dec):.0f}"
    return f"{x:.{digits - 1}e}"


def _exp_or_none(x: float) -> float | None:
    """exp(x), or None where x is not finite or exp(x) is not a finite float (an interval
    bound of a parameter the data leave open can lie hundreds of e-folds away)."""
    x = float(x)
    if not math.isfinite(x) or x > _LN_MAX:
        return None
    return math.exp(x)


_LN_MAX = math.log(np.finfo(np.float64).max)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan


def file_rows(datasets: Sequence[Dataset], preds: Sequence[np.ndarray], role: str,
              sigma: Sequence[float] | None = None) -> list[dict]:
    """Per-file RMS in the data's own units (kPa, MPa, Pa, or stretch)."""
    rows = []
    for i, (d, m) in enumerate(zip(datasets, preds)):
        use = d.used
        res = (m - d.measured)[use] / d.unit_scale
        rows.append({"file": d.name, "path": d.path, "kind": d.kind, "role": role,
                     "n": int(use.sum()), "unit": d.unit, "weight": d.weight,
                     "rms": _rms(res), "max_abs": float(np.max(np.abs(res))) if res.size else math.nan,
                     "noise_estimate": (float(sigma[i]) / d.unit_scale) if sigma is not None
                     else None,
                     "notes": list(d.notes)})
    return rows


def report_dict(result, validation: Sequence[Dataset] = (), val_preds: Sequence = (),
                *, base_info: dict | None = None, extra: dict | None = None) -> dict:
    """The content of ``report.json`` (plain data)."""
    prob = result.problem
    labels = result.labels
    vals = result.values
    se_log = result.stderr_log
    corr = result.correlation()
    p = result.params

    def num(x):
        x = float(x)
        return x if math.isfinite(x) else None

    interval = {l: [_exp_or_none(z - 2 * s), _exp_or_none(z + 2 * s)]
                for l, z, s in zip(labels, result.z, se_log)}
    rep = {
        "base": base_info or {},
        "law": prob.law,
        "free": labels,
        "values": {l: float(v) for l, v in zip(labels, vals)},
        "stderr": {l: num(v * s) for l, v, s in zip(labels, vals, se_log)},
        "stderr_log": {l: num(s) for l, s in zip(labels, se_log)},
        "interval_2sigma": interval,
        "status": dict(zip(labels, result.status)),
        "not_identified": [l for l, s in zip(labels, result.status) if s != "identified"],
        "near_singular_directions": [
            {"stderr_log": num(d["stderr_log"]), "singular_value_ratio": d["singular_value_ratio"],
             "components": d["components"]} for d in result.directions],
        "correlation": {"labels": labels,
                        "matrix": [[num(c) for c in row] for row in corr]},
        "residual_scale": result.residual_scale,
        "cost": result.cost,
        "n_points": int(result.residuals.size),
        "n_free": len(labels),
        "starts": result.starts,
        "iterations": {"function_evaluations": result.nfev, "jacobian_evaluations": result.njev},
        "wall_s": result.wall_s,
        "outliers": result.outliers,
        "files": (file_rows(prob.datasets, result.predictions, "fit", prob.sigma)
                  + file_rows(validation, val_preds, "validate")),
        "derived": {
            "lambda0": p.lambda0,
            "tau_small_strain_s": list(T.small_strain_tau_s(p)),
            "tau_beta_s_at_lambda0": list(p.tau_beta_s),
            "eta_beta_Ns_m": list(p.eta_beta_Ns_m),
            "eta_alpha_over_H_Pa_s": p.eta_alpha_Ns_m / p.thickness_m,
        },
        "params": p.to_mapping(),
        "bootstrap": result.bootstrap,
    }
    rep.update(extra or {})
    return rep


def format_summary(rep: dict) -> str:
    """A one-screen table of the fit."""
    lines = []
    files = rep["files"]
    fit_files = [f for f in files if f["role"] == "fit"]
    kinds = sorted({f["kind"] for f in fit_files})
    lines.append(f"fit: {len(fit_files)} file(s) ({', '.join(kinds)}; {rep['n_points']} points), "
                 f"{rep['n_free']} free parameters, {len(rep['starts'])} least-squares run(s), "
                 f"{rep['wall_s']:.1f} s; residual scale {rep['residual_scale']:.3g} "
                 "(1 = fits to the noise)")
    boot = rep.get("bootstrap") or {}
    bse = boot.get("stderr_log") or {}
    head = f"  {'parameter':22s} {'value':>12s} {'std.err':>10s} {'2σ interval':>25s}"
    if bse:
        head += f" {'boot σ(ln)':>10s}"
    lines.append(head + "  status")
    for l in rep["free"]:
        v, se = rep["values"][l], rep["stderr"][l]
        lo, hi = rep["interval_2sigma"][l]
        sev = se if se is not None else math.inf
        vs = format_value(v, sev)
        ses = f"{se:.2g}" if se is not None and rep["status"][l] == "identified" else "—"
        iv = (f"[{format_value(lo, sev)}, {format_value(hi, sev)}]"
              if lo is not None and rep["status"][l] == "identified" else "—")
        row = f"  {l:22s} {vs:>12s} {ses:>10s} {iv:>25s}"
        if bse:
            b = bse.get(l)
            row += f" {b:10.3g}" if b is not None and math.isfinite(b) else f" {'—':>10s}"
        lines.append(row + "  " + rep["status"][l])
    for d in rep["near_singular_directions"]:
        comp = " ".join(f"{w:+.2f}·ln {k}" for k, w in d["components"].items())
        se = d["stderr_log"]
        lines.append(f"  not determined by the data: {comp} (σ = "
                     f"{'∞' if se is None else f'{se:.3g}'} in log space)")
    lines.append(f"  {'file':30s} {'kind':8s} {'role':8s} {'n':>5s} {'RMS':>10s} "
                 f"{'noise':>10s} unit")
    for f in files:
        noise = f"{f['noise_estimate']:.4g}" if f.get("noise_estimate") is not None else ""
        lines.append(f"  {f['file'][:30]:30s} {f['kind']:8s} {f['role']:8s} {f['n']:5d} "
                     f"{f['rms']:10.4g} {noise:>10s} {f['unit']}")
    d = rep["derived"]
    lam0 = rep["params"]["lambda0"]
    where = ("above, and in fitted.toml" if any(l.startswith("tau_beta_s") for l in rep["free"])
             else "in fitted.toml")
    lines.append(f"  relaxation times: tau_beta_s ({where}) are the twin's, at its "
                 f"pre-stretch λ0 = {lam0:g}; the film relaxes λ0² = {lam0 * lam0:g}× faster at "
                 "small strain (τ = η λ²/(12 H μ))")
    lines.append("    film at small strain τ_i = tau_beta_s/λ0² = "
                 + ", ".join(f"{t:.4g}" for t in d["tau_small_strain_s"])
                 + " s;  twin tau_beta_s = "
                 + ", ".join(f"{t:.4g}" for t in d["tau_beta_s_at_lambda0"])
                 + " s;  twin η_βi = " + ", ".join(f"{e:.4g}" for e in d["eta_beta_Ns_m"])
                 + " N·s/m")
    comp = rep.get("law_comparison") or {}
    cand = comp.get("candidates") or {}
    if len(cand) > 1:
        lines.append(f"  dashpot law: {comp['chosen']}, chosen by {comp['chosen_by']}")
        for law, c in cand.items():
            if "cost" not in c:
                lines.append(f"    {law:10s} failed: {c.get('error', '')}")
                continue
            fit_rms = ", ".join(f"{v:.4g}" for v in c["fit_rms"].values())
            row = (f"    {law:10s} residual scale {c['residual_scale']:.4g}, fit RMS {fit_rms}")
            if c.get("validation_rms"):
                row += (", held-out RMS " + ", ".join(f"{v:.4g}" for v in
                                                       c["validation_rms"].values())
                        + f" (mean {c['validation_score']:.4g} × noise)")
            elif "validation_rms" in c:
                row += ", held-out prediction failed"
            nid = len(c.get("not_identified") or [])
            lines.append(row + (f"; {nid} not identified" if nid else "")
                         + ("  <- fitted.toml" if law == comp["chosen"] else
                            f"  -> fitted_{law}.toml"))
    elif comp and "tensile" in kinds:
        lines.append(f"  dashpot law: {comp['chosen']} ({comp['chosen_by']})")
    return "\n".join(lines)


def _toml_value(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v))
    return json.dumps(str(v))


def write_fitted_toml(path: str, result, *, preset: str | None, recommended_dt_s: float,
                      sources: Sequence[str] = (), law: str | None = None) -> float:
    """Write the fitted parameters as a file for ``--params`` / the node's ``params_file``.

    Every parameter is written (the fitted ones and the fixed ones they were fitted
    with), on top of the base preset when there was one, and `law` (the uniaxial dashpot
    law of the tensile files, for ``dea-twin tensile``) as ``tensile_law``. Returns the
    recommended step, reduced below the stability bound of the fitted set when the
    preset's is too large.
    """
    p = result.params
    dt = default_dt(p, recommended_dt_s, 4000.0).dt_s
    lines = ["# Parameters fitted by `dea-twin fit` (see report.json next to this file).",
             f"# Data: {', '.join(os.path.basename(s) for s in sources)}",
             f"# Fitted: {', '.join(result.labels)}",
             "# Small-strain relaxation times of the film: "
             + ", ".join(f"{t:.6g}" for t in T.small_strain_tau_s(p)) + " s; the twin's",
             f"# tau_beta_s below are the same branches at the pre-stretch lambda0 = {p.lambda0:g}",
             "# (x lambda0^2: the flow rule relaxes with tau = eta lambda^2/(12 H mu)), i.e.",
             "# eta_beta_Ns_m = " + ", ".join(f"{e:.6g}" for e in p.eta_beta_Ns_m) + "."]
    if preset:
        lines.append(f'base = "{preset}"')
    if law:
        lines.append(f'tensile_law = "{law}"')
    lines.append(f"recommended_dt_s = {dt!r}")
    lines.append("")
    lines.append("[params]")
    for k, v in p.to_mapping().items():
        lines.append(f"{k} = {_toml_value(v)}")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return dt


# --- plots ------------------------------------------------------------------------------------
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _grid(n: int):
    cols = min(n, 3)
    rows = int(math.ceil(n / cols))
    return rows, cols


def write_plots(out_dir: str, result, validation: Sequence[Dataset] = (),
                val_preds: Sequence = (), *, title: str = "") -> list[str]:
    """``fit_files.png`` (measured vs model per file), ``residuals.png``, ``correlations.png``,
    and ``overview.png`` when there are tensile files (:func:`plot_overview`)."""
    plt = _plt()
    prob = result.problem
    items = ([(d, m, "fit") for d, m in zip(prob.datasets, result.predictions)]
             + [(d, m, "validation") for d, m in zip(validation, val_preds)])
    paths = []
    rows, cols = _grid(len(items))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, (d, m, role) in zip(axes.ravel(), items):
        use = d.used
        if d.kind == TENSILE:
            ax.plot(d.drive[use], d.measured[use] / d.unit_scale, ".", ms=2.5, color="0.55",
                    label="measured")
            if (~use).any():
                ax.plot(d.drive[~use], d.measured[~use] / d.unit_scale, "x", color="tab:red",
                        label="outlier (dropped)")
            ax.plot(d.drive, m / d.unit_scale, "-", lw=1.4,
                    color="tab:blue" if role == "fit" else "tab:orange", label=f"model ({role})")
            ax.set_xlabel("stretch λ")
            ax.set_ylabel(f"nominal stress ({d.unit})")
        else:
            ax.plot(d.t_s[use], d.measured[use], ".", ms=2.5, color="0.55", label="measured")
            ax.plot(d.t_s, m, "-", lw=1.2, color="tab:blue" if role == "fit" else "tab:orange",
                    label=f"model ({role})")
            ax.set_xlabel("t (s)")
            ax.set_ylabel("stretch λ")
        ax.set_title(f"{d.name} [{role}]", fontsize=9)
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(items):]:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    p = os.path.join(out_dir, "fit_files.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(len(items), 1, figsize=(8, 1.9 * len(items) + 0.4), squeeze=False)
    for ax, (d, m, role) in zip(axes[:, 0], items):
        use = d.used
        res = (m - d.measured) / d.unit_scale
        ax.plot(d.t_s[use], res[use], ".", ms=2, color="tab:blue" if role == "fit" else "tab:orange")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(f"model − data\n({d.unit})", fontsize=8)
        ax.set_title(f"{d.name} [{role}]  RMS {_rms(res[use]):.3g} {d.unit}", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    p = os.path.join(out_dir, "residuals.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    labels = result.labels
    c = result.correlation()
    n = len(labels)
    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * n, 0.6 + 0.5 * n))
    im = ax.imshow(np.nan_to_num(c, nan=0.0), vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n), labels, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(n), labels, fontsize=7)
    for i in range(n):
        for j in range(n):
            txt = "n.i." if not np.isfinite(c[i, j]) else f"{c[i, j]:.2f}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=6)
    fig.colorbar(im, ax=ax, fraction=0.046)
    ax.set_title("correlations of ln p at the optimum", fontsize=9)
    fig.tight_layout()
    p = os.path.join(out_dir, "correlations.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    if any(d.kind == TENSILE for d, _, _ in items):
        paths.append(plot_overview(os.path.join(out_dir, "overview.png"), result, validation,
                                   val_preds, title=title))
    return paths


def plot_overview(path: str, result, validation: Sequence[Dataset] = (),
                  val_preds: Sequence = (), *, title: str = "") -> str:
    """One figure of every tensile file: stress–stretch loops (left), stress over time (right).

    Measured points grey, fitted files blue, held-out files orange.
    """
    plt = _plt()
    prob = result.problem
    items = ([(d, m, "fit") for d, m in zip(prob.datasets, result.predictions)
              if d.kind == TENSILE]
             + [(d, m, "validation") for d, m in zip(validation, val_preds) if d.kind == TENSILE])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    blues = plt.cm.Blues(np.linspace(0.5, 0.95, max(1, sum(r == "fit" for _, _, r in items))))
    ib = 0
    for d, m, role in items:
        if role == "fit":
            color = blues[ib]
            ib += 1
        else:
            color = "tab:orange"
        rms = _rms(((m - d.measured) / d.unit_scale)[d.used])
        label = f"{d.name} ({role}, RMS {rms:.2g} {d.unit})"
        a1.plot(d.drive, d.measured / d.unit_scale, ".", ms=1.8, color="0.6")
        a1.plot(d.drive, m / d.unit_scale, "-", lw=1.3, color=color)
        a2.plot(d.t_s, d.measured / d.unit_scale, ".", ms=1.8, color="0.6")
        a2.plot(d.t_s, m / d.unit_scale, "-", lw=1.3, color=color, label=label)
    unit = items[0][0].unit if items else "kPa"
    a1.set_xlabel("stretch λ")
    a1.set_ylabel(f"nominal stress ({unit})")
    a2.legend(fontsize=7, loc="upper right")
    a2.set_xlabel("t (s)")
    a2.set_ylabel(f"nominal stress ({unit})")
    a2.set_xscale("symlog", linthresh=10.0)
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.set_title("measured (grey) and model: loading–unloading loops", fontsize=9)
    a2.set_title("the same files over time", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
