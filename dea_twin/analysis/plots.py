"""Figures (matplotlib, Agg) and an optional Rerun recording of a sweep."""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

__all__ = ["plot_sweep_summary", "plot_frequency", "plot_statics", "plot_map", "write_rrd",
           "freq_tag"]


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def freq_tag(f: float) -> str:
    """File-name tag for a frequency: 0.01 -> '0p01Hz'."""
    return f"{f:g}".replace(".", "p").replace("-", "m") + "Hz"


def plot_sweep_summary(results, path: str, title: str = "") -> None:
    """Amplitude and loop width vs f (log axis), and phase lag vs f."""
    plt = _plt()
    rows = [r.row for r in results]
    f = np.array([r["freq_hz"] for r in rows])
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4), dpi=90)
    ax[0].semilogx(f, [r["amplitude_pp"] for r in rows], "o-", label="amplitude p-p")
    ax[0].semilogx(f, [r["loop_width_mid"] for r in rows], "s--", label="loop width at offset")
    ax[0].set_xlabel("frequency (Hz)")
    ax[0].set_ylabel("stretch (-)")
    ax[0].legend(fontsize=8)
    ax[0].grid(True, which="both", alpha=0.3)
    ax[1].semilogx(f, [r["phase_lag_deg"] for r in rows], "o-", color="C2")
    ax[1].set_xlabel("frequency (Hz)")
    ax[1].set_ylabel("phase lag of λ behind U (deg)")
    ax[1].grid(True, which="both", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_frequency(res, path: str, title: str = "") -> None:
    """λ(t) from rest, phase portrait (λ, dλ/dt) and hysteresis loop (U, λ) at one frequency."""
    plt = _plt()
    fig, ax = plt.subplots(1, 4, figsize=(15, 3.3), dpi=70)
    ax[0].plot(res.rest_t_s, res.rest_y[:, 0], lw=0.6)
    ax[0].set_xlabel("t (s)")
    ax[0].set_ylabel("λ (-)")
    ax[0].set_title("response from rest", fontsize=9)
    ax[1].plot(res.rest_y[:, 0], res.rest_y[:, 1], lw=0.4, color="0.6", label="from rest")
    ax[2].plot(res.rest_u_V, res.rest_y[:, 0], lw=0.4, color="0.6", label="from rest")
    if res.orbit_y.size:
        ax[1].plot(res.orbit_y[:, 0], res.orbit_y[:, 1], lw=1.4, color="C3", label="periodic orbit")
        ax[2].plot(res.orbit_u_V, res.orbit_y[:, 0], lw=1.4, color="C3", label="periodic orbit")
    ax[1].set_xlabel("λ (-)")
    ax[1].set_ylabel("dλ/dt (1/s)")
    ax[1].set_title("phase portrait", fontsize=9)
    ax[2].set_xlabel("U (V)")
    ax[2].set_ylabel("λ (-)")
    ax[2].set_title("hysteresis loop", fontsize=9)
    ax[2].legend(fontsize=7)
    d = res.poincare_dist
    if d.size:
        n = np.arange(d.size)
        ax[3].semilogy(n[d > 0], d[d > 0], ".", ms=3)
        ax[3].axhline(res.settle_tol, ls=":", color="k", label="settle tolerance")
        ax[3].legend(fontsize=7)
    ax[3].set_xlabel("cycle n")
    ax[3].set_ylabel("distance to the orbit at t = nT")
    ax[3].set_title("Poincaré section", fontsize=9)
    fig.suptitle(title or f"{res.row['freq_hz']:g} Hz", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_statics(curve, path: str, title: str = "", breakdown=None) -> None:
    """The relaxed curve, its lock and limit point; `breakdown` (λ, U): where E reaches E_B."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=90)
    ax.plot(curve.stretch, curve.voltage_V / 1e3)
    if breakdown is not None and np.isfinite(breakdown[1]):
        ax.plot([breakdown[0]], [breakdown[1] / 1e3], "mx", ms=9,
                label=f"dielectric breakdown {breakdown[1]:.0f} V")
    ax.axvline(curve.lock_stretch, ls=":", color="k", label=f"Gent lock λ = {curve.lock_stretch:.4g}")
    if curve.limit_stretch is not None:
        ax.plot([curve.limit_stretch], [curve.limit_voltage_V / 1e3], "rv",
                label=f"limit point {curve.limit_voltage_V:.0f} V")
    if curve.query_stretch is not None:
        ax.plot([curve.query_stretch], [curve.query_voltage_V / 1e3], "ko",
                label=f"λ = {curve.query_stretch:g}: {curve.query_voltage_V:.0f} V")
    finite = curve.voltage_V[np.isfinite(curve.voltage_V)]
    if finite.size:
        ax.set_ylim(0, min(finite.max(), 3 * np.median(finite) + 1) / 1e3 * 1.05)
    ax.set_xlabel("λ (-)")
    ax.set_ylabel("U (kV), relaxed equilibrium")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_map(freqs: Sequence[float], amps: Sequence[float], grid: np.ndarray, path: str,
             label: str) -> None:
    """Heat map of one metric over frequency (columns, log) × amplitude (rows)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=90)
    im = ax.pcolormesh(np.arange(len(freqs) + 1), np.arange(len(amps) + 1), grid, shading="flat")
    ax.set_xticks(np.arange(len(freqs)) + 0.5, [f"{f:g}" for f in freqs])
    ax.set_yticks(np.arange(len(amps)) + 0.5, [f"{a:g}" for a in amps])
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("amplitude (V)")
    fig.colorbar(im, ax=ax, label=label)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_rrd(results, path: str, app_id: str = "dea_twin_sweep") -> bool:
    """Write the sweep into a Rerun recording; returns False when rerun-sdk is missing."""
    try:
        import rerun as rr
    except ImportError:
        return False
    rec = rr.RecordingStream(app_id)
    rec.save(path)
    for res in results:
        tag = freq_tag(res.row["freq_hz"])
        base = f"/sweep/{tag}"
        if res.rest_t_s.size:
            step = max(1, res.rest_t_s.size // 20000)  # keep the file small
            rec.send_columns(f"{base}/from_rest/stretch",
                             indexes=[rr.TimeColumn("sim_time", duration=res.rest_t_s[::step])],
                             columns=rr.Scalars.columns(scalars=res.rest_y[::step, 0]))
        if res.orbit_y.size:
            rec.log(f"{base}/phase_portrait", rr.LineStrips2D([res.orbit_y[:, :2]]), static=True)
            rec.log(f"{base}/hysteresis",
                    rr.LineStrips2D([np.column_stack([res.orbit_u_V / 1e3, res.orbit_y[:, 0]])]),
                    static=True)
    rows = [r.row for r in results]
    for key in ("amplitude_pp", "phase_lag_deg", "loop_width_mid"):
        vals = np.array([r[key] for r in rows], dtype=float)
        idx = np.arange(len(rows))
        rec.send_columns(f"/sweep/summary/{key}", indexes=[rr.TimeColumn("freq_index", sequence=idx)],
                         columns=rr.Scalars.columns(scalars=vals))
    rec.flush()
    rec.disconnect()
    return os.path.exists(path)
