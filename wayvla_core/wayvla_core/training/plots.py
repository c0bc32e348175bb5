"""losses.png: the training and validation curves of a run's log."""

from __future__ import annotations

from pathlib import Path


def plot_losses(log: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ("ce", "fm") if any("ce" in r for r in log) else ("obj_frames", "obj_frames_yaw")  # a vision-only run
    titles = {"ce": "planner cross-entropy", "fm": "flow-matching loss", "obj_frames": "image read-out loss",
              "obj_frames_yaw": "image read-out yaw error"}
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for i, key in enumerate(keys):
        t = [r for r in log if key in r]
        ax[i].plot([r["step"] for r in t], [r[key] for r in t], label="train", lw=0.8)
        v = [r for r in log if f"val_{key}" in r]
        if v:
            ax[i].plot([r["step"] for r in v], [r[f"val_{key}"] for r in v], "o-", label="validation")
        ax[i].set_title(titles[key])
        ax[i].set_xlabel("step")
        ax[i].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
