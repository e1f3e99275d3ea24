"""Offline probe of the world-model blocks: every variant trains on the same episodes and batches, and reports the losses,
latent health, both gates' entropy, routing information and largest load, and at the end each gate's MI with the known
mode of held-out transitions, against shuffled labels.

    python bench/probe.py --data synthetic --updates 3000 --every 1000 --out results/probe-synthetic.csv
    python bench/probe.py --data synthetic-offset --variants prism moe --updates 2000 --every 1000
    python bench/probe.py --data agent --checkpoint runs/walker-run__prism-k4__small-v3__s1/model.pt
    python bench/probe.py --data random --variants mlp prism prism-earlier prism-unit-mixture prism-log-residual \
        prism-linear-residual moe prism-full-width --updates 1000 --every 250 --out results/probe.csv
    python bench/probe.py --data random --variants mlp prism prism-tau0.25 prism-tau0.1 \
        --out results/probe-gate-temperature.csv

results/probe.csv and results/probe-gate-temperature.csv were made before the deterministic TD target; the rows of the
layernorm gate, top-2 and the feedback temperature (options since removed) by `python eval.py probe` at commit 71cc956;
those of the routing and responsibility objectives, the logits input and the recent balance by this file at fa16d36.
"""

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import envs  # noqa: E402
import eval as ev  # noqa: E402
import tdmpc  # noqa: E402
import train  # noqa: E402
from train import UsageError  # noqa: E402

PROBE_SETTINGS = {"model_size": 1, "mlp_dim": 128, "enc_dim": 128, "latent_dim": 64, "batch_size": 64}
DEFAULT_VARIANTS = {  # --variants' default: name -> AgentConfig overrides of PROBE_SETTINGS ("prism": the default agent)
    "mlp": {"dynamics": "mlp"},
    "prism": {},
    "moe": {"dynamics": "moe"},
}
LAB_VARIANTS = {  # named by --variants only
    "prism-tau0.25": {"tau_start": 0.25, "tau_end": 0.25},  # a sharp gate from the start
    "prism-tau0.1": {"tau_start": 0.1, "tau_end": 0.1},
    "prism-tau2": {"tau_start": 2.0},
    "prism-full-width": {"expert_dim": 128},
    "prism-earlier": {"mixture": "unit", "residual": "log"},  # the block before the mixture and residual fixes
    "prism-unit-mixture": {"mixture": "unit"},
    "prism-log-residual": {"residual": "log"},
    "prism-linear-residual": {"residual": "linear"},  # the paper's z_t+1 = z_t + sum_k w_k v_k, as SimNorm allows
}
PROBE_VARIANTS = DEFAULT_VARIANTS | LAB_VARIANTS
Variant = Literal[tuple(PROBE_VARIANTS)]  # --variants' choices


@dataclass
class Probe:
    """Offline probe of the world-model blocks, every variant on the same episodes and batches: the losses, latent health,
    both gates' entropy, routing information and largest load, and at the end each gate's argmax's MI (bits) with the known
    mode of held-out transitions, against shuffled labels. --data synthetic: a piecewise-linear system, its mode (of 4) set
    by 2 hyperplanes of the state; synthetic-offset: the same with every other episode moved --offset along a direction
    that changes no mode (a nuisance, as posture is for contacts; the last two episodes are held out, one of each, and the
    gate's I(offset; argmax) in nats is reported); agent: --checkpoint's planner's episodes (eval mode), the mode its
    foot contacts; random: uniform random actions on --task (no mode, so no MI)."""

    data: Literal["synthetic", "synthetic-offset", "agent", "random"] = "synthetic"
    """what the blocks train on (see above)"""
    offset: float = 10.0
    """with --data synthetic-offset: the nuisance offset's length (the state's own norm is ~2)"""
    checkpoint: Path | None = None
    """with --data agent: the trained agent whose episodes are recorded"""
    task: str = "walker-run"
    """with --data random: the task"""
    variants: list[Variant] = field(default_factory=lambda: list(DEFAULT_VARIANTS))
    """variants to train (PROBE_VARIANTS: AgentConfig overrides of PROBE_SETTINGS; the default leaves out LAB_VARIANTS)"""
    episodes: int = 5
    """episodes: all but the held-out last one (two with synthetic-offset) train"""
    updates: int = 2000
    """gradient updates per variant"""
    every: int = 500
    """write a row every this many updates (training metrics averaged over them)"""
    permutations: int = 200
    """shuffled-label draws of the MI baseline"""
    seed: int = 0
    """seed of the data, the batches and the initial weights"""
    out: Path = Path("results/probe.csv")
    """output CSV"""


def synthetic_episodes(episodes: int, seed: int, length: int = 200, obs_dim: int = 12, action_dim: int = 4, offset: float = 0.0):
    """A switched linear system with known modes: mode(x) = 2 [h1.x > 0] + [h2.x > 0], x' = 0.9 Q_m x + B_m a + c_m + noise
    with Q_m orthogonal, r = tanh(w_m.x + v_m.a). Returns episodes (obs (L+1, O), action (L, A), reward (L,)) of uniform
    random actions, and each transition's mode (L,). offset > 0 adds a nuisance: a unit direction d orthogonal to h1 and h2
    that nothing sees (Q_m, B_m, c_m, w_m and the noise act on the rest, and x's coordinate along d is carried over
    unchanged), with every other episode started offset along d: the shift changes no mode, transition or reward."""
    rng = np.random.default_rng(1000 + seed)  # the draws below, one after another, fix the system
    hyperplanes = rng.normal(size=(2, obs_dim))
    rotations = np.linalg.qr(rng.normal(size=(4, obs_dim, obs_dim)))[0]  # (4, O, O)
    inputs = rng.normal(size=(4, obs_dim, action_dim)) * 0.3
    offsets = rng.normal(size=(4, obs_dim)) * 0.3
    reward_w = rng.normal(size=(4, obs_dim)) * 0.5
    reward_v = rng.normal(size=(4, action_dim)) * 0.5
    keep, carry, d = np.eye(obs_dim), np.zeros((obs_dim, obs_dim)), None  # the projection off d, and d d^T
    if offset > 0:  # its own generator: the system without the nuisance stays as it was
        extra = np.random.default_rng(2000 + seed).normal(size=(obs_dim, 1))
        d = np.linalg.qr(np.concatenate([hyperplanes.T, extra], 1))[0][:, 2]  # orthogonal to h1 and h2
        carry = np.outer(d, d)
        keep = np.eye(obs_dim) - carry
        rotations, inputs, offsets, reward_w = keep @ rotations @ keep, keep @ inputs, offsets @ keep, reward_w @ keep
    out, modes = [], []
    for episode in range(episodes):
        x = rng.normal(size=obs_dim)
        if d is not None and episode % 2:
            x = x + offset * d
        xs, actions, rewards, mode = [], [], [], []
        for _ in range(length):
            a = rng.uniform(-1, 1, action_dim)
            m = int(2 * (hyperplanes[0] @ x > 0) + (hyperplanes[1] @ x > 0))
            xs.append(x)
            actions.append(a)
            mode.append(m)
            rewards.append(np.tanh(reward_w[m] @ x + reward_v[m] @ a))
            noise = keep @ rng.normal(size=obs_dim)
            x = 0.9 * rotations[m] @ x + carry @ x + inputs[m] @ a + offsets[m] + 0.01 * noise
        out.append((np.array(xs + [x], np.float32), np.array(actions, np.float32), np.array(rewards, np.float32)))
        modes.append(np.array(mode))
    return out, modes


def random_episodes(task: str, episodes: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Episodes of uniform random actions: (obs (L+1, O), action (L, A), reward (L,)) each."""
    env, rng, out = envs.make_env(task, seed), np.random.default_rng(seed), []
    for _ in range(episodes):
        obs, actions, rewards, done = [env.reset()], [], [], False
        while not done:
            actions.append(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
            o, r, done, _ = env.step(actions[-1])
            obs.append(o)
            rewards.append(r)
        out.append((np.stack(obs), np.stack(actions), np.array(rewards, np.float32)))
    return out


def agent_episodes(checkpoint: Path, episodes: int, seed: int) -> tuple[list, list]:
    """The planner's episodes (eval mode, evaluation seed) of a checkpoint, and each step's foot contacts as one int."""
    agent, config, task_envs = ev.load_agent(checkpoint, seed=seed)
    record = []
    tdmpc.evaluate(agent, task_envs[0], episodes, task=ev.chosen_task(config, None)[1], record=record)
    modes = [(r["contacts"] * (2 ** np.arange(r["contacts"].shape[1]))).sum(1) for r in record]
    return [(r["obs"], r["action"], r["reward"]) for r in record], modes


def held_out_metrics(agent: tdmpc.TDMPC2, held: list, modes: list, permutations: int, seed: int) -> dict:
    """Each gate's argmax's MI (bits) with the held-out modes and its shuffled p95; with two held-out episodes (one of each
    offset) the dynamics gate's I(offset; argmax) in nats."""
    mode, row = np.concatenate(modes), {}
    for name, reward in (("", False), ("reward_", True)):
        argmax = np.concatenate([ev.gate_weights(agent, obs, action, reward=reward) for obs, action, _ in held]).argmax(1)
        mi = ev.mi_test(argmax, mode, permutations, seed)
        row |= {f"{name}mode_mi_bits": mi["mi_bits"], f"{name}mode_mi_shuffled_p95": mi["shuffled_p95"]}
        if len(held) == 2 and not reward:
            offset = np.repeat([0, 1], [len(held[0][1]), len(held[1][1])])
            row["offset_mi_nats"] = ev.mutual_information(argmax, offset) * np.log(2)
    return row


def held_out_episodes(cmd: Probe) -> int:
    """The last two episodes with --data synthetic-offset (one of each offset), else the last one."""
    return 2 if cmd.data == "synthetic-offset" else 1


def probe_variant(cfg: tdmpc.AgentConfig, episodes: list, modes: list | None, cmd: Probe) -> list[dict]:
    """Train one agent for --updates on all but the held-out episodes (the same batches for any cfg); every --every updates
    a row of training metrics averaged since the last, the held-out latent variance and rank, and at the end, given modes,
    held_out_metrics."""
    torch.manual_seed(cmd.seed)
    held_out = held_out_episodes(cmd)
    obs_dim, action_dim, length = episodes[0][0].shape[1], episodes[0][1].shape[1], len(episodes[0][1])
    agent = tdmpc.TDMPC2(cfg, obs_dim, action_dim, episode_lengths=(length,))
    buffer = tdmpc.ReplayBuffer(len(episodes) * length, obs_dim, action_dim, cfg.horizon, length, seed=cmd.seed)
    for episode in episodes[:-held_out]:
        buffer.add(*episode)
    held = episodes[-held_out:]
    held_obs = torch.as_tensor(np.concatenate([obs for obs, *_ in held]))
    rows, window = [], []
    for i in range(1, cmd.updates + 1):
        metrics = agent.update(*buffer.sample(cfg.batch_size, agent.device)[:3])
        window.append({k: float(v) for k, v in metrics.items() if v.numel() == 1})  # the losses and gate statistics
        if i % cmd.every == 0:
            with torch.no_grad():
                z = agent.model.encode(held_obs)  # (., latent)
            row = {"update": i} | {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            rows.append(row | {"latent_var": float(z.var(0).mean()), "latent_rank": float(tdmpc.effective_rank(z))})
            window = []
    if modes is not None and cfg.dynamics != "mlp":
        rows[-1] |= held_out_metrics(agent, held, modes[-held_out:], cmd.permutations, cmd.seed)
    return rows


def probe_data(cmd: Probe) -> tuple[list, list | None]:
    """The episodes of --data and their modes (None for random actions)."""
    if cmd.data == "random":
        return random_episodes(cmd.task, cmd.episodes, cmd.seed), None
    if cmd.data == "agent":
        return agent_episodes(cmd.checkpoint, cmd.episodes, cmd.seed)
    return synthetic_episodes(cmd.episodes, cmd.seed, offset=cmd.offset if cmd.data == "synthetic-offset" else 0.0)


def run_probe(cmd: Probe) -> None:
    ev.require_positive(cmd, "updates", "every", "permutations")
    held_out = held_out_episodes(cmd)
    if cmd.episodes < held_out + 1:
        raise UsageError(f"--episodes must be at least {held_out + 1} ({held_out} held out), got {cmd.episodes}")
    if (cmd.data == "agent") != (cmd.checkpoint is not None):
        raise UsageError("--data agent needs --checkpoint (the agent whose episodes are recorded), and only it takes one")
    episodes, modes = probe_data(cmd)
    rows = []
    for name in cmd.variants:
        start = time.perf_counter()
        cfg = tdmpc.AgentConfig(**PROBE_SETTINGS | PROBE_VARIANTS[name])
        rows += [{"data": cmd.data, "variant": name} | row for row in probe_variant(cfg, episodes, modes, cmd)]
        print(f"{name}: {cmd.updates} updates in {time.perf_counter() - start:.0f} s", flush=True)
    columns = ["variant", "update", "reward_loss", "identity_ratio", "latent_rank", "gate_entropy", "gate_routing"]
    columns += ["expert_load_max", "reward_gate_entropy", "reward_gate_routing", "gate_loss"]
    if modes is not None:
        columns += ["mode_mi_bits", "mode_mi_shuffled_p95", "reward_mode_mi_bits"] + ["offset_mi_nats"] * (held_out == 2)
    ev.print_table(rows, columns)
    ev.write_csv(cmd.out, rows)
    print(f"-> {cmd.out}")


def cli(argv: list[str]) -> int:
    """The command line; errors a user can fix become one line and exit code 2 (as eval.py's)."""
    cmd = train.parse_cli(lambda: tyro.cli(Probe, args=argv, prog="bench/probe.py"))
    try:
        run_probe(cmd)
        return 0
    except (UsageError, train.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli(sys.argv[1:]))
