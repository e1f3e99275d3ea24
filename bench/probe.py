"""eval.py probe with the lab's variants and data: blocks from before the mixture and residual fixes, a fixed gate
temperature, full-width experts, and uniform-random-action episodes of a task (--data random). results/probe.csv and
results/probe-gate-temperature.csv were made with them (before the deterministic TD target):

    python bench/probe.py --data random --variants mlp prism prism-earlier prism-unit-mixture prism-log-residual \
        prism-linear-residual moe prism-full-width --updates 1000 --every 250 --out results/probe.csv
    python bench/probe.py --data random --variants mlp prism prism-tau0.25 prism-tau0.1 \
        --out results/probe-gate-temperature.csv
"""

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import envs  # noqa: E402
import eval as ev  # noqa: E402
import train  # noqa: E402
from train import UsageError  # noqa: E402

VARIANTS = ev.PROBE_VARIANTS | {  # name -> AgentConfig overrides of eval.PROBE_SETTINGS
    "prism-tau0.25": {"tau_start": 0.25, "tau_end": 0.25},  # a sharp gate from the start
    "prism-tau0.1": {"tau_start": 0.1, "tau_end": 0.1},
    "prism-tau2": {"tau_start": 2.0},
    "prism-full-width": {"expert_dim": 128},
    "prism-earlier": {"mixture": "unit", "residual": "log"},  # the block before the mixture and residual fixes
    "prism-unit-mixture": {"mixture": "unit"},
    "prism-log-residual": {"residual": "log"},
    "prism-linear-residual": {"residual": "linear"},  # the paper's z_t+1 = z_t + sum_k w_k v_k, as SimNorm allows
}


@dataclass
class LabProbe(ev.Probe):
    """eval.py probe (see its --help) with more variants (bench/probe.py VARIANTS) and --data random: uniform random actions
    on --task (no mode, so no MI)."""

    data: Literal["synthetic", "agent", "random"] = "synthetic"
    """what the blocks train on: eval.py probe's synthetic or agent, or random (see above)"""
    variants: list[str] = field(default_factory=lambda: list(ev.PROBE_VARIANTS))
    """variants to train (names of bench/probe.py VARIANTS: eval.PROBE_VARIANTS and the lab's)"""
    task: str = "walker-run"
    """with --data random: the task"""


def random_episodes(task: str, episodes: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Episodes of uniform random actions: (obs (L+1, O), action (L, A), reward (L,)) each."""
    env, rng, out = envs.make_env(task, seed), np.random.default_rng(seed), []
    for _ in range(episodes):
        obs, done = [env.reset()], False
        actions, rewards = [], []
        while not done:
            actions.append(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
            o, r, done, _ = env.step(actions[-1])
            obs.append(o), rewards.append(r)
        out.append((np.stack(obs), np.stack(actions), np.array(rewards, np.float32)))
    return out


def main(cmd: LabProbe) -> None:
    data = (random_episodes(cmd.task, cmd.episodes, cmd.seed), None) if cmd.data == "random" else None
    ev.run_probe(cmd, VARIANTS, data)


if __name__ == "__main__":
    try:
        main(train.parse_cli(lambda: tyro.cli(LabProbe)))
    except UsageError as e:
        sys.exit(f"error: {e}")
