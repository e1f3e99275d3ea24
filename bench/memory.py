"""Resident memory over many updates and plans (a leak shows as a slope) and the replay buffer's bytes against its
capacity: a check for leaks (growing lists, graphs kept alive), not a result of the paper.

    python bench/memory.py --updates 20000 --out results/memory.json
"""

import dataclasses
import json
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import envs  # noqa: E402
import eval as ev  # noqa: E402
import tdmpc  # noqa: E402
import train  # noqa: E402


def rss_mb() -> float:
    """Resident memory of this process in MB (0 off Linux)."""
    statm = Path("/proc/self/statm")
    return int(statm.read_text().split()[1]) * resource.getpagesize() / 2**20 if statm.exists() else 0.0


@dataclass
class Memory:
    """Resident memory over many updates and plans (a leak shows as a slope), and the replay buffer's size vs capacity."""

    updates: int = 20_000
    """gradient updates to run"""
    every: int = 500
    """sample the resident set size every this many updates"""
    plan_every: int = 10
    """one act() per this many updates"""
    task: str = "walker-run"
    """task whose observation and action sizes are used"""
    model_size: int = 1
    """model-size preset; the widths below shrink it so that 20k updates take minutes on a CPU (a leak does not depend on
    width)"""
    mlp_dim: int | None = 64
    latent_dim: int | None = 32
    enc_dim: int | None = 64
    batch_size: int = 64
    num_samples: int = 64
    capacity: int = 500_000
    """replay capacity (agent steps) whose memory is predicted and then measured by filling it"""
    out: Path = Path("results/memory.json")


def run_memory(cmd: Memory) -> None:
    ev.require_positive(updates=cmd.updates, every=cmd.every, plan_every=cmd.plan_every, capacity=cmd.capacity)
    env = envs.make_env(cmd.task, 0)
    cfg = tdmpc.AgentConfig(
        model_size=cmd.model_size,
        mlp_dim=cmd.mlp_dim,
        latent_dim=cmd.latent_dim,
        enc_dim=cmd.enc_dim,
        batch_size=cmd.batch_size,
        num_samples=cmd.num_samples,
        num_elites=16,
    )
    agent = tdmpc.TDMPC2(cfg, env.obs_dim, env.action_dim)
    rng = np.random.default_rng(0)
    buffer = tdmpc.ReplayBuffer(20 * env.episode_length, env.obs_dim, env.action_dim, cfg.horizon, env.episode_length)
    for _ in range(20):
        length = env.episode_length
        buffer.add(
            rng.normal(size=(length + 1, env.obs_dim)).astype(np.float32),
            rng.uniform(-1, 1, (length, env.action_dim)).astype(np.float32),
            rng.random(length).astype(np.float32),
        )
    obs, samples = np.zeros(env.obs_dim, np.float32), []
    start = time.perf_counter()
    for i in range(1, cmd.updates + 1):
        agent.update(*buffer.sample(cfg.batch_size, agent.device)[:3])
        if i % cmd.plan_every == 0:
            agent.act(obs, t0=False)
        if i % cmd.every == 0:
            samples.append((i, rss_mb()))
    steady = np.array(samples[len(samples) // 5 :])  # skip the allocator's warm-up
    slope = float(np.polyfit(steady[:, 0], steady[:, 1], 1)[0] * 10_000) if len(steady) > 1 else float("nan")

    # the replay buffer: bytes predicted from its capacity, and the growth of RSS when it is filled
    before = rss_mb()
    big = tdmpc.ReplayBuffer(cmd.capacity, env.obs_dim, env.action_dim, cfg.horizon, env.episode_length)
    length = env.episode_length
    chunk = (
        np.zeros((length + 1, env.obs_dim), np.float32),
        np.zeros((length, env.action_dim), np.float32),
        np.zeros(length, np.float32),
    )
    while big.num_rows + length + 1 <= len(big.obs):
        big.add(*chunk)
    rows = len(big.obs)
    predicted = rows * (4 * (env.obs_dim + env.action_dim + 1) + 8 + 8)  # float32 obs/action/reward, int64 task and start
    result = {
        "updates": cmd.updates,
        "seconds": time.perf_counter() - start,
        "rss_mb": samples,
        "rss_slope_mb_per_10k_updates": slope,
        "rss_first_mb": samples[0][1],
        "rss_last_mb": samples[-1][1],
        "buffer_capacity_steps": cmd.capacity,
        "buffer_bytes_predicted": predicted,
        "buffer_nbytes": big.nbytes,
        "buffer_rss_growth_mb": rss_mb() - before,
        "buffer_mb_per_million_steps": big.nbytes / 2**20 / cmd.capacity * 1e6,
        "task": cmd.task,
        "config": dataclasses.asdict(cfg),
    }
    cmd.out.parent.mkdir(parents=True, exist_ok=True)
    cmd.out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"RSS {samples[0][1]:.1f} -> {samples[-1][1]:.1f} MB over {cmd.updates} updates: {slope:+.2f} MB per 10k updates; "
        f"replay buffer of {cmd.capacity} steps: {big.nbytes / 2**20:.1f} MB (predicted {predicted / 2**20:.1f}), "
        f"RSS grew {result['buffer_rss_growth_mb']:.1f} MB when filled -> {cmd.out}"
    )


if __name__ == "__main__":
    try:
        run_memory(train.parse_cli(lambda: tyro.cli(Memory)))
    except train.UsageError as e:
        sys.exit(f"error: {e}")
