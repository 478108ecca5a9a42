"""Plots of a dataset trial in the style of the paper's Fig. 6 (PNG, Agg backend)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["plot_trial"]


def plot_trial(ds, trial: int, out: str | Path) -> Path:
    """Tensions and pitch lengths per stage over one trial, the same products' pitch
    deviations l2 − l1 and l3 − l1, and the chamber temperatures; each product's stage-k
    value is drawn at the time it was in stage k.  Returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out {out}: the plot is written as PNG, name it *.png")
    rows = ds.trial(trial)
    fig, ax = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    colors = ("tab:blue", "tab:orange", "tab:green")
    for k in (1, 2, 3):
        t = rows[f"time_s_{k}"]
        ax[0].plot(t, rows[f"t{k}"], color=colors[k - 1], lw=1, label=f"$t_{k}$")
        ax[0].plot(t, rows[f"t{k}_sp"], color=colors[k - 1], lw=0.8, ls="--")
        ax[1].plot(t, rows[f"l{k}"], color=colors[k - 1], lw=1, label=f"$l_{k}$")
        ax[3].plot(t, rows[f"Gamma{k}"], color=colors[k - 1], lw=1, label=rf"$\Gamma_{k}$")
    t3 = rows["time_s_3"]
    ax[2].plot(rows["time_s_2"], rows["l2"] - rows["l1"], color=colors[1], lw=1,
               label="$l_2-l_1$")
    ax[2].plot(t3, rows["l3"] - rows["l1"], color=colors[2], lw=1.2, label="$l_3-l_1$")
    ax[2].axhline(0.0, color="k", lw=0.5)
    ax[0].set_ylabel("tension [N]\n(dashed: set point)")
    ax[1].set_ylabel("pitch length [um]")
    ax[2].set_ylabel("deviation [um]\n(same product)")
    ax[3].set_ylabel("chamber [degC]")
    ax[3].set_xlabel("time the product is in the stage [s]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=8, ncol=3)
    kind = ds.manifest.get("kind", "")
    name = ds.manifest.get("scenarios", [{}] * (trial + 1))
    title = name[trial].get("name", "") if trial < len(name) else ""
    fig.suptitle(f"R2R line, {kind} trial {trial} {title}".strip())
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
