#!/usr/bin/env python3
"""The paper's Figure 5 (a, b) from `learner cpc-matrix --out FILE.json`.

Usage:
    python3 launch/plot_cpc_matrix.py FILE.json OUT.png

One panel per split in the JSON (validation: held-out expert episodes;
non-expert: other behaviour): row k is the prediction step (W_k), column j
the candidate frame z_{t+j}, the colour the softmax over j of
z_{t+j}^T W_k c_t averaged over anchors and windows; the title gives the
diagonal mass (the mean probability on the right frame; 1/K is chance).
"""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    with open(sys.argv[1]) as f:
        summary = json.load(f)
    splits = summary["splits"]
    k = summary["steps"]
    fig, axes = plt.subplots(1, len(splits), figsize=(4.2 * len(splits), 4), squeeze=False)
    for ax, s in zip(axes[0], splits):
        im = ax.imshow(s["matrix"], vmin=0.0, vmax=1.0, cmap="viridis")
        ax.set_title(
            f"{s['split']}: diagonal mass {s['diagonal_mass']:.2f}\n"
            f"({s['episodes']} episodes, {s['windows']} windows; chance {1 / k:.2f})",
            fontsize=9,
        )
        ax.set_xlabel("candidate frame t + j")
        ax.set_ylabel("prediction step k (W_k)")
        ticks = list(range(k))
        ax.set_xticks(ticks, [str(j + 1) for j in ticks])
        ax.set_yticks(ticks, [str(j + 1) for j in ticks])
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"CPC predictions ({summary['checkpoint']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(sys.argv[2], dpi=110)


if __name__ == "__main__":
    main()
