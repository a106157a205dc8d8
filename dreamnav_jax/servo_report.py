"""servo's report: its table as text, and the figure of the first episodes' trajectories over the scene's map."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dreamnav_jax.fileio import atomic_path
from dreamnav_jax.pairuav import geometry


def format_servo(result: dict) -> str:
    noise = result["noise"]
    lines = [f"closed-loop servoing on {result['episodes']} episodes of {result['split']} (start {result['start_error_m']:.0f} m "
             f"from the target on average; at most {result['max_steps']} steps; stop below {result['stop'][0]:g} deg and "
             f"{result['stop'][1]:g} m; actuator noise {noise[0]:g} deg, {noise[1]:g} m; success within "
             f"{result['success_radius_m']:g} m in 3-D)",
             f"{'policy':24s} {'1-step SR':>9s} {'1-step err':>10s} {'loop SR':>8s} {'final err':>9s} {'median':>7s} "
             f"{'steps':>6s} {'stopped':>8s} {'s/step':>7s}"]
    for policy, row in result["table"].items():
        lines.append(f"{policy:24s} {row['one_step_success']:9.1%} {row['one_step_error_m']:8.1f} m "
                     f"{row['closed_loop_success']:8.1%} {row['final_error_m']:7.1f} m {row['median_final_error_m']:5.1f} m "
                     f"{row['mean_steps']:6.2f} {row['stopped']:8.1%} {row['seconds_per_episode_step']:7.2f}")
    return "\n".join(lines)


def plot_trajectories(result: dict, scenes: dict, index, path: Path, *, count: int = 4) -> None:
    """The first `count` episodes on their scene's map: start, target, and each policy's positions step by step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dreamnav_jax.synth.world import draw_map

    count = min(count, result["episodes"])
    fig, axes = plt.subplots(1, count, figsize=(4.6 * count, 5.8), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    building_of = {name: b for b, name in enumerate(index.buildings)}
    for e, ax in enumerate(axes[0]):
        b = building_of[result["buildings"][e]]
        draw_map(ax, scenes[b])
        fa, fb = result["frame_a"][e], result["frame_b"][e]
        orbit = geometry.camera_position(*geometry.step_state(np.linspace(0, geometry.frame_step(geometry.NUM_FRAMES), 400)))
        ax.plot(orbit[:, 0], orbit[:, 1], color="white", lw=0.6, alpha=0.5)
        src = geometry.camera_position(*geometry.orbit_state(fa))
        tgt = geometry.camera_position(*geometry.orbit_state(fb))
        for p, (policy, run) in enumerate(result["runs"].items()):
            states = np.asarray(run["states"])[: run["steps"][e] + 1, e]
            xyz = geometry.camera_position(states[:, 0], states[:, 1])
            # each action moves along the orbit (azimuth and distance together): arcs between the stops
            along = np.linspace(0, 1, 24)[None, :, None]
            moved = (states[:-1, None] + along * (states[1:, None] - states[:-1, None])).reshape(-1, 2)
            arc = geometry.camera_position(moved[:, 0], moved[:, 1]) if len(moved) else xyz
            colour = colours[p % len(colours)]
            ax.plot(arc[:, 0], arc[:, 1], "-", color=colour, lw=1.2, label=f"{policy} ({run['error_m'][-1][e]:.0f} m)")
            ax.plot(xyz[1:, 0], xyz[1:, 1], "o", color=colour, ms=3)
        ax.scatter([src[0]], [src[1]], marker="s", s=60, color="white", edgecolor="black", zorder=4, label="start")
        ax.scatter([tgt[0]], [tgt[1]], marker="*", s=160, color="yellow", edgecolor="black", zorder=4, label="target")
        ax.set_xlim(-230, 230)
        ax.set_ylim(-230, 230)
        ax.set_title(f"{result['buildings'][e]}: frame {fa} -> {fb}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, frameon=False)
    fig.suptitle("closed-loop trajectories seen from above (final 3-D error to the target in brackets)", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)
