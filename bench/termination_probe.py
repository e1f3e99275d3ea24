"""Why an episodic agent ends its episodes: per evaluation episode of a Gymnasium MuJoCo checkpoint, its length, whether
it terminated, the env's reward terms (Gymnasium's info["reward_*"], summed), the executed actions' mean squared size and
saturation, the torso's height (a planar body's pitch too) at the end, and the agent's own Q(z_t, pi(z_t)) along the
episode (a negative value of a live state says the agent prefers ending the episode). One CSV row per episode.

    python bench/termination_probe.py --checkpoints runs/Ant-v5__{prism-k4,mlp}__small-v3-compile__s1/model.pt \
        --episodes 5 --out results/analysis/termination-probe.csv

--retrain N: from a finished run's checkpoint.pt (agent and buffer), N more updates of a copy of the agent on its
buffer laid out two ways, terminal flag on the last action only (each terminal state at the last rollout step of a
slice) or followed by horizon - 1 absorbing transitions (tdmpc.ReplayBuffer's); then the termination head's recall at
the buffer's terminal states, encoded and rolled out 1..H steps, its false-positive rate, and Q before the end.

    python bench/termination_probe.py --retrain 3000 --checkpoints runs/Ant-v5__{mlp,prism-k4}__small-v3-compile__s1/checkpoint.pt \
        --out results/analysis/termination-retrain.csv

--lead K: from a finished run's checkpoint.pt, the approach to each terminal state of its buffer, k = 1..K steps before
it (k = 1: the terminal action): Q of the action taken (training's, with exploration noise), of the policy's mean
action and of the best of 256 uniform random actions (can any action still save the episode, by the agent's own Q?),
the torso's height and the share of states whose ballistic apex z + max(vz, 0)^2 / 2g is past Ant's 1.0 m limit; and
the termination head's recall at the terminal states rolled out 1..H steps. One CSV row per checkpoint and k.

    python bench/termination_probe.py --lead 8 --checkpoints runs/Ant-v5__{prism-k4,mlp}__small-v4-compile__s1/checkpoint.pt \
        --out results/analysis/termination-lead.csv
"""

from __future__ import annotations

import copy
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import eval as ev  # noqa: E402
import tdmpc  # noqa: E402


@dataclass
class Args:
    checkpoints: list[Path]
    episodes: int = 5  # evaluation episodes per checkpoint (eval seeds as eval.py's)
    out: Path = Path("results/analysis/termination-probe.csv")
    seed: int = 0  # planner noise and evaluation env seed offset
    retrain: int = 0  # >0: updates per buffer layout from each checkpoint.pt (see the module docstring)
    lead: int = 0  # >0: steps before each terminal state of each checkpoint.pt's buffer (see the module docstring)


VERTICAL_VELOCITY = {"Ant-v5": 15}  # obs index of the torso's vz where the 1.0 m limit ends episodes (apex: nan elsewhere)


@torch.no_grad()
def episode(agent, env, seed: int) -> dict:
    """One planner episode in eval mode with the env's info dicts captured; its summary row."""
    infos, inner = [], env._env.step

    def step(action):
        out = inner(action)
        infos.append(out[4])
        return out

    env._env.step = step
    torch.manual_seed(seed)
    obs, done, actions, values, t = env.reset(), False, [], [], 0
    while not done:
        z = agent.model.encode(torch.as_tensor(obs, device=agent.device)[None])
        values.append(float(agent.model.q(z, agent.model.policy(z)[1], kind="avg")[0, 0]))  # at the prior's mean action
        action = agent.act(obs, t0=t == 0, eval_mode=True)
        obs, _, done, info = env.step(action)
        actions.append(action)
        t += 1
    env._env.step = inner
    actions = np.array(actions)
    terms = {k: float(sum(i[k] for i in infos)) for k in infos[0] if k.startswith("reward_")}
    planar = type(env._env.unwrapped).__name__ in ("HopperEnv", "Walker2dEnv")  # qpos: x, z, pitch; else a free joint's z
    height, angle = (env._data.qpos[1], env._data.qpos[2]) if planar else (env._data.qpos[2], float("nan"))
    return {
        "length": t,
        "terminated": int(info["terminated"]),
        "return": round(sum(terms.values()), 2) if terms else float("nan"),
        **{k: round(v, 2) for k, v in terms.items()},
        "action_sq_mean": round(float((actions**2).sum(1).mean()), 3),
        "saturated": round(float((np.abs(actions) > 0.95).mean()), 3),
        "end_height": round(float(height), 3),
        "end_pitch": round(float(angle), 3),
        "q_first": round(values[0], 2),
        "q_mean": round(float(np.mean(values)), 2),
        "q_min": round(float(np.min(values)), 2),
    }


def episodes_of(buf: dict, horizon: int):
    """(obs (L+1, O), action (L, A), reward (L,), terminated) of each episode of a buffer saved before absorbing
    transitions: its slice starts run consecutively from the episode's first row to its (L - horizon)-th."""
    starts = buf["starts"].numpy()
    jumps = np.nonzero(np.diff(starts) != 1)[0]
    for a, b in zip(starts[np.r_[0, jumps + 1]], starts[np.r_[jumps, len(starts) - 1]]):
        end = b + horizon  # the episode's last observation row
        obs, action, reward = buf["obs"][a : end + 1], buf["action"][a:end], buf["reward"][a:end]
        yield obs.numpy(), action.numpy(), reward.numpy(), bool(buf["terminal"][end - 1])


@torch.no_grad()
def head_report(agent, buffer: tdmpc.ReplayBuffer, rng) -> dict:
    """The termination head and Q at a buffer's terminal states (the first terminal flag of each terminated episode)."""
    m, H = agent.model, agent.cfg.horizon
    flags = buffer.terminal[: buffer.num_rows]
    ends = torch.nonzero((flags == 1) & (torch.roll(flags, 1) == 0)).squeeze(1)  # terminal actions
    p = lambda z: torch.sigmoid(m.terminal_logit(z)).squeeze(-1)  # noqa: E731
    out = {"terminal_states": len(ends), "recall_encoded": float((p(m.encode(buffer.obs[ends + 1])) > 0.5).float().mean())}
    for k in range(1, H + 1):  # rolled out k steps, the k-th action the terminal one
        z = m.encode(buffer.obs[ends - k + 1])
        for j in range(k):
            z = m.next(z, buffer.action[ends - k + 1 + j])
        out[f"recall_rolled{k}"] = float((p(z) > 0.5).float().mean())
    live = torch.as_tensor(rng.choice(np.nonzero((flags == 0).numpy())[0], 5000))
    out["false_positive"] = float((p(m.encode(buffer.obs[live + 1])) > 0.5).float().mean())
    z = m.encode(buffer.obs[ends])
    out["q_terminal_action"] = float(m.q(z, buffer.action[ends], kind="avg").mean())
    out["reward_terminal_action"] = float(buffer.reward[ends].mean())
    out["q_live"] = float(m.q(m.encode(buffer.obs[live]), buffer.action[live], kind="avg").mean())
    return {k: round(v, 4) for k, v in out.items()}


def retrain(checkpoint: Path, updates: int, seed: int) -> list[dict]:
    """Both layouts' reports, before and after `updates` updates of a copy of the agent (same seed for both)."""
    agent, config, _ = ev.load_agent(checkpoint)
    buf = torch.load(checkpoint, map_location="cpu", weights_only=True)["buffer"]
    rows, cfg = [], agent.cfg
    for layout in ("last-step", "absorbing"):
        shape = buf["counts"][2] + 1, buf["obs"].shape[1], buf["action"].shape[1], cfg.horizon, 1000
        buffer = tdmpc.ReplayBuffer(*shape, seed=seed, absorbing=layout == "absorbing")
        for obs, action, reward, terminated in episodes_of(buf, cfg.horizon):
            buffer.add(obs, action, reward, terminated=terminated)
        learner, rng = copy.deepcopy(agent), np.random.default_rng(seed)
        torch.manual_seed(seed)
        rows.append({"checkpoint": str(checkpoint), "layout": layout, "updates": 0} | head_report(learner, buffer, rng))
        for _ in range(updates):
            obs, action, reward, _, terminal = buffer.sample(cfg.batch_size, "cpu")
            learner.update(obs, action, reward, None, terminal)
        rows.append({"checkpoint": str(checkpoint), "layout": layout, "updates": updates} | head_report(learner, buffer, rng))
        print(rows[-2], rows[-1], sep="\n", flush=True)
    return rows


@torch.no_grad()
def lead(checkpoint: Path, steps: int, seed: int) -> list[dict]:
    """The approach to each terminal state of a checkpoint.pt's buffer: one row per step k before it (module docstring),
    each with the checkpoint's head_report."""
    agent, config, _ = ev.load_agent(checkpoint)
    buf, m = torch.load(checkpoint, map_location="cpu", weights_only=True)["buffer"], agent.model
    n = buf["counts"][0]
    saved = SimpleNamespace(num_rows=n, **{key: buf[key][:n] for key in ("obs", "action", "reward", "terminal")})
    base = {"checkpoint": str(checkpoint)} | head_report(agent, saved, np.random.default_rng(seed))
    flags = saved.terminal.numpy()
    ends = np.nonzero((flags == 1) & (np.roll(flags, 1) == 0))[0]  # the terminal actions' rows, as head_report's
    q = lambda z, a: m.q(z, a, kind="avg").squeeze(-1)  # noqa: E731
    rows, generator, vz_index = [], torch.Generator().manual_seed(seed), VERTICAL_VELOCITY.get(config["task"])
    for k in range(1, steps + 1):
        r = torch.as_tensor(ends - k + 1)
        z, obs, action = m.encode(saved.obs[r]), saved.obs[r].numpy(), saved.action[r]
        random_actions = torch.rand(256, *action.shape, generator=generator) * 2 - 1
        height = obs[:, 0]  # Gymnasium MuJoCo's first observation: the torso's height
        above = float((height + np.maximum(obs[:, vz_index], 0) ** 2 / (2 * 9.81) > 1.0).mean()) if vz_index else float("nan")
        row = {
            "k": k,
            "q_taken": float(q(z, action).mean()),
            "q_policy": float(q(z, m.policy(z)[1]).mean()),
            "q_best_random": float(torch.stack([q(z, a) for a in random_actions]).max(0).values.mean()),
            "height": float(height.mean()),
            "apex_above_1m": above,  # the share of states whose ballistic apex is past the limit, nan for other tasks
        }
        rows.append(base | {key: round(v, 3) for key, v in row.items()})
        print(rows[-1], flush=True)
    return rows


def main(args: Args) -> None:
    rows = []
    for checkpoint in args.checkpoints if args.lead else []:
        rows += lead(checkpoint, args.lead, args.seed)
    for checkpoint in args.checkpoints if args.retrain and not args.lead else []:
        rows += retrain(checkpoint, args.retrain, args.seed)
    for checkpoint in [] if args.retrain or args.lead else args.checkpoints:
        agent, config, (env,) = ev.load_agent(checkpoint, seed=args.seed)
        for e in range(args.episodes):
            row = {"checkpoint": str(checkpoint), "task": config["task"], "episode": e} | episode(agent, env, args.seed + e)
            print(row, flush=True)
            rows.append(row)
    ev.write_csv(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(tyro.cli(Args))
