"""Times official TD-MPC2's act() and update() on walker-run's sizes (24-dim state, 6-dim action), eager, on the CPU,
for bench/speed.py --official. Runs in official's own environment (bench/official.sh makes it), never in ours.

    OFFICIAL_TDMPC2=/tmp/official/tdmpc2 /tmp/official-venv/bin/python bench/official_tdmpc2.py SIZE THREADS REPEATS

Prints one JSON line: plan_s and update_s, medians over REPEATS calls after 5 untimed ones, and the parameter count
(target networks left out), with a replay buffer of 4 episodes of 500 random transitions.
"""

import json
import os
import statistics
import sys
import time

OFFICIAL = os.environ["OFFICIAL_TDMPC2"]
sys.path.insert(0, OFFICIAL)

import torch  # noqa: E402
from common import MODEL_SIZE  # noqa: E402
from common.buffer import Buffer  # noqa: E402
from common.parser import cfg_to_dataclass  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from tensordict.tensordict import TensorDict  # noqa: E402
from tdmpc2 import TDMPC2  # noqa: E402

OBS_DIM, ACTION_DIM, EPISODE = 24, 6, 500


def official_config(size: int):
    """Official's config.yaml for single-task walker-run at `size`, with the fields its launcher fills in at run time."""
    cfg = OmegaConf.load(os.path.join(OFFICIAL, "config.yaml"))
    cfg.update(MODEL_SIZE[size])
    cfg.update(task="walker-run", tasks=["walker-run"], task_title="Walker Run", multitask=False, task_dim=0, compile=False,
               model_size=size, steps=100_000, seed_steps=1000, obs="state", obs_shape={"state": [OBS_DIM]},
               action_dim=ACTION_DIM, episode_length=EPISODE, episode_lengths=None, obs_shapes=None, action_dims=None,
               bin_size=(cfg.vmax - cfg.vmin) / (cfg.num_bins - 1), work_dir="official-work")  # fmt: skip
    return cfg_to_dataclass(cfg)


def random_episode() -> TensorDict:
    """One episode in official's buffer layout: the first row's action, reward and termination are NaN (no transition)."""
    steps = EPISODE + 1
    action, reward, terminated = torch.rand(steps, ACTION_DIM) * 2 - 1, torch.rand(steps), torch.zeros(steps)
    for tensor in (action, reward, terminated):
        tensor[0] = float("nan")
    obs = torch.randn(steps, OBS_DIM)
    return TensorDict(obs=obs, action=action, reward=reward, terminated=terminated, batch_size=(steps,))


def median_seconds(fn, repeats: int, warmup: int = 5) -> float:
    times = []
    for i in range(warmup + repeats):
        start = time.perf_counter()
        fn()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(size: int, threads: int, repeats: int) -> None:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = official_config(size)
    agent, buffer = TDMPC2(cfg), Buffer(cfg)
    for _ in range(4):
        buffer.add(random_episode())
    obs = torch.randn(OBS_DIM)
    agent.act(obs, t0=True)
    plan_s = median_seconds(lambda: agent.act(obs, t0=False), repeats)
    update_s = median_seconds(lambda: agent.update(buffer), repeats)
    params = sum(p.numel() for name, p in agent.model.named_parameters() if "_target" not in name and "detach" not in name)
    print(json.dumps({"impl": "official", "size": size, "threads": threads, "plan_s": plan_s, "update_s": update_s,
                      "params": params}))  # fmt: skip


if __name__ == "__main__":
    main(*map(int, sys.argv[1:4]))
