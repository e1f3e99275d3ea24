"""What a trained gate routes by: the dynamics gate's weights over a finished run's whole replay buffer, grouped by the age
of the data (equal bins of episode index, oldest first): each bin's mean weight per expert (its load) and mean per-sample
entropy, and the information the age carries about the expert, I(age bin; expert) = H(mean load) - mean_bin H(load),
nats: 0 when every bin has the same load, however sharp the gate; and, on the argmax expert, the age's information within
posture strata (k-means clusters of the observations), with the strata's own: age that is only posture falls to ~0. Needs the run's checkpoint.pt (the buffer), which
stays on the machine that trained it.

    python bench/gate_age.py --runs runs/walker-run__prism-k4-layernorm-gate-balance0.01-dyn__small-v3__s1 \
        --out results/analysis/gate-age.csv
"""

import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import eval as ev  # noqa: E402
import prism  # noqa: E402


@dataclass
class GateAge:
    runs: list[Path]
    """run directories, each with checkpoint.pt"""
    bins: int = 5
    """age bins of equal episode counts"""
    strata: int = 4
    """posture strata: k-means clusters of the stored observations (eval.posture_strata)"""
    permutations: int = 20
    """within-stratum shuffles of the conditional MI's baseline (the buffer is large: few are needed)"""
    out: Path = Path("results/analysis/gate-age.csv")


def buffer_episodes(buf: dict) -> tuple[np.ndarray, np.ndarray]:
    """The rows of a saved replay buffer that hold an action, and each one's episode. Episodes are found from the slice
    starts, which run consecutively within an episode and jump at its end, so truncated (resumed, interrupted) episodes of
    any length count too; a row is acted unless it is an episode's last, the one observation without an action, or an
    absorbing transition after a terminal state (a terminal flag after a terminal flag)."""
    starts, rows = buf["starts"].numpy(), np.arange(buf["counts"][0])
    firsts = starts[np.r_[True, np.diff(starts) != 1]]  # each episode's first row
    last_rows = np.r_[firsts[1:] - 1, len(rows) - 1]
    episode = np.searchsorted(firsts, rows, side="right") - 1
    terminal = buf["terminal"][: len(rows)].numpy() if "terminal" in buf else np.zeros(len(rows))
    acted = ~np.isin(rows, last_rows) & ~((terminal == 1) & (np.r_[0, terminal[:-1]] == 1))
    return rows[acted], episode[acted]


def buffer_gates(run: Path) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Dynamics-gate weights (N, K) at every stored (obs, action) of the run's buffer, each row's episode and observation."""
    agent, config, _ = ev.load_agent(run / "checkpoint.pt")
    buf = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)["buffer"]
    rows, episode = buffer_episodes(buf)
    obs, action, task = buf["obs"][rows], buf["action"][rows], buf["task"][rows]
    if not isinstance(agent.model.dynamics.head, prism.PrismBlock):
        raise SystemExit(f"{run}: the dynamics of this run has no gate (family {config['agent']['dynamics']})")
    with torch.no_grad():
        task = task if agent.model.multitask else None
        w = agent.model.next(agent.model.encode(obs, task), action, task, diagnostics=True)[1]["w"]  # (N, K)
    return w, episode, obs.numpy()


def main(cmd: GateAge) -> None:
    out = []
    for run in cmd.runs:
        w, episode, obs = buffer_gates(run)
        age = np.minimum(episode * cmd.bins // (episode.max() + 1), cmd.bins - 1)
        bins = [age == b for b in range(cmd.bins)]
        loads = torch.stack([w[torch.from_numpy(m)].mean(0) for m in bins])  # (bins, K), equal-sized bins
        age_info = float(prism.gate_entropy(loads.mean(0)) - prism.gate_entropy(loads).mean())
        strata, argmax = ev.posture_strata(obs, cmd.strata), w.argmax(1).numpy()  # age within posture clusters
        within = ev.conditional_mi_test(argmax, age, strata, cmd.permutations, 0)["cmi_bits"] * np.log(2)
        posture = ev.mutual_information(argmax, strata) * np.log(2)
        print(
            f"{run.name}: I(age bin; expert) {age_info:.3f} nats; argmax: I(age; argmax | posture) {within:.3f}, "
            f"I(posture; argmax) {posture:.3f} nats"
        )
        for b, (m, load) in enumerate(zip(bins, loads)):
            entropy, first, last = prism.gate_entropy(w[torch.from_numpy(m)]).mean(), episode[m].min(), episode[m].max()
            print(f"  episodes {first:3d}-{last:3d}: load {' '.join(f'{x:.2f}' for x in load)}, entropy {entropy:.2f} nats")
            out.append({"run": run.name, "age_bin": b, "first_episode": int(first), "last_episode": int(last),
                        "entropy": round(float(entropy), 4), "age_information": round(age_info, 4),
                        "age_argmax_within_posture_nats": round(within, 4), "posture_argmax_nats": round(posture, 4),
                        **{f"load{k}": round(float(x), 4) for k, x in enumerate(load)}})  # fmt: skip
    cmd.out.parent.mkdir(parents=True, exist_ok=True)
    with open(cmd.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(out[0]))
        writer.writeheader()
        writer.writerows(out)
    print(f"wrote {cmd.out}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(tyro.cli(GateAge))
