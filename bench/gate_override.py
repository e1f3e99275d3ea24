"""What a trained dynamics gate does for the planner: a checkpoint's evaluation returns with its gate as learned, replaced by
the uniform mixture (w = 1/K), and replaced by its own argmax (a one-hot w), on the same evaluation episodes (seeds).
A gate whose switching costs the planner scores higher uniform; one whose experts specialised loses there.

    python bench/gate_override.py --checkpoints runs/walker-run__prism-k4__small-v3__s1/model.pt \
        --episodes 5 --out results/analysis/gate-override.csv

The rows of the responsibility objective (since removed) in results/analysis/gate-override.csv ran at commit fa16d36.
"""

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import eval as ev  # noqa: E402
import prism  # noqa: E402
import tdmpc  # noqa: E402
import train  # noqa: E402


@dataclass
class GateOverride:
    checkpoints: list[Path]
    """model.pt (or checkpoint.pt) files of prism or moe runs"""
    episodes: int = 5
    """evaluation episodes per gate"""
    threads: int = 1
    out: Path = Path("results/analysis/gate-override.csv")


def overridden(gate: prism.Gate, mode: str):
    """gate's forward as learned, uniform or one-hot at its argmax."""
    learned = gate.forward
    if mode == "uniform":
        return lambda c, tau: torch.full_like(learned(c, tau), 1.0 / gate.bias.numel())
    if mode == "argmax":
        return lambda c, tau: F.one_hot(learned(c, tau).argmax(-1), gate.bias.numel()).float()
    return learned


def main(cmd: GateOverride) -> None:
    torch.set_num_threads(cmd.threads)
    rows = []
    for checkpoint in cmd.checkpoints:
        for mode in ("learned", "uniform", "argmax"):
            agent, config, task_envs = ev.load_agent(checkpoint)  # the same evaluation seeds for every mode
            gate = agent.model.dynamics.head.gate
            gate.forward = overridden(gate, mode)
            torch.manual_seed(0)
            returns = tdmpc.evaluate(agent, task_envs[0], cmd.episodes)
            rows.append({"model": ev.label(config), "task": config["task"], "gate": mode, "mean": float(np.mean(returns))})
            rows[-1] |= {"std": float(np.std(returns)), "returns": " ".join(f"{r:.1f}" for r in returns)}
            print(f"{checkpoint}: {mode} gate, return {rows[-1]['mean']:.1f} +- {rows[-1]['std']:.1f}", flush=True)
    ev.write_csv(cmd.out, rows)
    ev.print_table(rows, ["model", "task", "gate", "mean", "std"])


if __name__ == "__main__":
    main(train.parse_cli(lambda: tyro.cli(GateOverride)))
