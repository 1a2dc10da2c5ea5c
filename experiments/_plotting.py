"""Figures for the experiments: matplotlib without a display, saved under experiments/out/."""

import pathlib


def subplots(*args, **kwargs):
    """`plt.subplots` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kwargs)


def save(fig, out: pathlib.Path, name: str) -> None:
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / name, dpi=110)
    print(f"plot saved to {out / name}")
