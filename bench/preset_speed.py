"""The cost a CPU user sees: plan + update time of the agent train.py --preset small builds, for the mlp and PRISM
variants, timed in one process one call of each in turn (a rotating order), one thread; ratios to the mlp are medians
of per-round ratios, so a slow spell of the machine hits every variant alike.

    python bench/preset_speed.py --variants mlp prism --rounds 40 --out results/speed-preset-small.csv
    python bench/preset_speed.py --variants mlp prism --compile --out results/speed-preset-small-compiled.csv

The rows prism-layernorm-gate* and prism-routing-gate of results/speed-preset-small*.csv (the layernorm gate and top-2,
since removed) come from this script at commit 71cc956; results/speed-preset-small-responsibility*.csv (the gate
objectives, the logits input and the recent balance, since removed) at fa16d36.
"""

import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import envs  # noqa: E402
import eval as ev  # noqa: E402
import probe  # noqa: E402  (bench/probe.py)
import tdmpc  # noqa: E402
import train  # noqa: E402


@dataclass
class PresetSpeed:
    variants: list[str] = field(default_factory=lambda: ["mlp", "prism", "prism-routing"])
    """names of bench/probe.py's PROBE_VARIANTS (AgentConfig settings on top of the preset)"""
    preset: str = "small"
    """train.py preset whose agent is timed"""
    task: str = "walker-run"
    rounds: int = 40
    """timed rounds (one act() and one update() of every variant each)"""
    threads: int = 1
    compile: bool = False
    """TDMPC2.compile every agent first (train.py --compile); more warm-up calls then, for the graphs to settle"""
    out: Path = Path("results/speed-preset-small.csv")


def main(cmd: PresetSpeed) -> None:
    torch.set_num_threads(cmd.threads)
    env, settings = envs.make_env(cmd.task, 0), train.PRESETS[cmd.preset][1]
    obs, agents, batches = env.reset(), {}, {}
    for name in cmd.variants:
        torch.manual_seed(0)
        cfg = tdmpc.AgentConfig(**settings | probe.PROBE_VARIANTS[name])
        agents[name] = tdmpc.TDMPC2(cfg, env.obs_dim, env.action_dim)
        batches[name] = ev.random_batch(agents[name], env.obs_dim)
        if cmd.compile:
            agents[name].compile()
        for _ in range(20 if cmd.compile else 5):  # warm-up
            agents[name].act(obs, t0=False)
            agents[name].update(*batches[name])
    times = {name: {"plan_s": [], "update_s": []} for name in agents}
    for r in range(cmd.rounds):
        for name in cmd.variants[r % len(agents) :] + cmd.variants[: r % len(agents)]:
            agent = agents[name]
            start = time.perf_counter()
            agent.act(obs, t0=False)
            middle = time.perf_counter()
            agent.update(*batches[name])
            times[name]["plan_s"].append(middle - start)
            times[name]["update_s"].append(time.perf_counter() - middle)
    base = times.get("mlp")
    rows = []
    for name, t in times.items():
        steps = [p + u for p, u in zip(t["plan_s"], t["update_s"])]
        plan_ms, update_ms = 1e3 * statistics.median(t["plan_s"]), 1e3 * statistics.median(t["update_s"])
        row = {"variant": name, "plan_ms": plan_ms, "update_ms": update_ms, "step_ms": 1e3 * statistics.median(steps)}
        if base is not None:
            ratios = [s / (p + u) for s, p, u in zip(steps, base["plan_s"], base["update_s"])]
            row["vs_mlp"], (row["vs_mlp_q1"], _, row["vs_mlp_q3"]) = statistics.median(ratios), statistics.quantiles(ratios)
        rows.append(row | {"rounds": cmd.rounds, "threads": cmd.threads, "preset": cmd.preset, "compile": cmd.compile})
    ev.write_csv(cmd.out, rows)
    ev.print_table(rows, ["variant", "plan_ms", "update_ms", "step_ms", "vs_mlp", "vs_mlp_q1", "vs_mlp_q3"])
    print(f"vs_mlp: median over rounds of (plan + update) / the mlp's in the same round -> {cmd.out}")


if __name__ == "__main__":
    main(train.parse_cli(lambda: tyro.cli(PresetSpeed)))
