"""Lab timings beyond the paper's Table II (eval.py speed): each variant in a fresh process with its peak memory, the
batched world-model rollout's steps/s and an env step, several sittings, interleaved PRISM / mlp ratios, official TD-MPC2
timed beside ours, each row's matmul GFLOP and the rate it ran at, and a capacity-matched mlp.

    python bench/speed.py --sizes 1 5 --dynamics mlp prism --num-experts 4 --sittings 3 --compile
    python bench/speed.py --sizes 1 --dynamics mlp prism --num-experts 4 --interleave --repeats 40
    bash bench/official.sh run --compile                    # beside official TD-MPC2 (see bench/README.md)

On a shared or virtual machine one sitting's ratio can be 1.25-1.4x off (the host slows the cores for seconds to
minutes): ratios are medians of per-sitting ratios (--sittings) or of per-round ratios in one process (--interleave).
"""

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import envs  # noqa: E402
import eval as ev  # noqa: E402
import prism  # noqa: E402
import tdmpc  # noqa: E402
import train  # noqa: E402
from train import UsageError, resolve_device  # noqa: E402

HERE = Path(__file__).resolve().parent


@dataclass
class BenchSpeed(ev.Speed):
    """eval.py speed's table, each variant in a fresh process, with peak memory (peak_mem_mb), world-model steps/s of a
    (num_samples x horizon) dynamics + reward rollout (wm_steps_per_s), an env step (env_s, agent_step_s = plan + update +
    env step), and: --sittings, --interleave, --official, --gram-schmidt, a capacity-matched mlp, matmul GFLOP per plan and
    update (plan_gflop, update_gflop) and the rate they ran at (gflop_per_s)."""

    out: Path = Path("results/speed-bench.csv")
    match_k: int = 4
    """also time an mlp whose mlp_dim gives dynamics + reward the parameter count of PRISM K=match_k's (0: none)"""
    mlp_dim: int | None = None
    """override the preset's mlp width (experts get mlp_dim // 2, as in training)"""
    gram_schmidt: Literal["auto", "loop", "fused"] = "auto"
    """PRISM's Gram-Schmidt and mixture: auto as in training (fused when compiled, Eq. 5's loop in eager), or forced"""
    interleave: bool = False
    """time a size's variants in one process, one call of each in turn (a rotating order): vs_mlp is the median of the
    per-round ratios of plan + update to the mlp's, with quartiles (no memory columns)"""
    sittings: int = 1
    """repeat the whole sitting (every variant in a fresh process, official after each size) this many times, the order
    rotated each time; rows give medians over sittings, the ratios medians of per-sitting ratios"""
    official: Path | None = None
    """also time official TD-MPC2 at each size: the tdmpc2/ directory of a CPU-patched checkout (bench/README.md)"""
    official_python: str = "python"
    """the Python of official's environment (a venv with tensordict, torchrl, hydra-core)"""


def fresh_processes():
    """A pool that runs each call in a fresh process forked from one that only imported torch (peak memory per row, and
    no variant inherits another's compiled graphs, allocator state or warm caches)."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["torch", "torch._dynamo", "envs", "tdmpc"])
    return concurrent.futures.ProcessPoolExecutor(1, mp_context=context, max_tasks_per_child=1)


def gflop(fn) -> float:
    """GFLOP of the matmuls in one fn() call (torch's FlopCounterMode: 2 per multiply-add, backward included). Elementwise
    work (LayerNorm, Mish, softmax, Gram-Schmidt's products) is not counted: the floor a perfect matmul kernel leaves."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def machine(device: str) -> str:
    """The GPU's name, or the CPU's model, core count, vector ISA and whether oneDNN finds bf16 units on it."""
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    cpuinfo = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    model = next((line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")), "")
    bf16 = "bf16 units" if tdmpc.cpu_has_bf16_units() else "no bf16 units"
    return f"{model or 'unknown CPU'} ({os.cpu_count()} cores, {torch.backends.cpu.get_cpu_capability()}, {bf16})"


def fused_form(cmd: BenchSpeed) -> bool | None:
    return None if cmd.gram_schmidt == "auto" else cmd.gram_schmidt == "fused"


def timed_agent(cmd: BenchSpeed, size, family, num_experts, mlp_dim, env, compile: bool):
    """eval.speed_agent with PRISM in --gram-schmidt's form (compilation is lazy: this form is traced)."""
    timed = dataclasses.replace(cmd, compile=compile)
    agent = ev.speed_agent(timed, size, family, num_experts, env, mlp_dim=mlp_dim)
    for block in agent.model.moe_blocks() if fused_form(cmd) is not None else []:
        block.fused = fused_form(cmd)
    return agent, ev.random_batch(agent, env.obs_dim)


def flop_columns(cmd: BenchSpeed, size, family, num_experts, mlp_dim) -> dict:
    """plan_gflop and update_gflop of one act() and one update(), counted on an eager copy (the compiled graph's FLOPs
    are the same), PRISM in the timed form of Gram-Schmidt."""
    env = envs.make_env(cmd.task, 0)
    agent, batch = timed_agent(cmd, size, family, num_experts, mlp_dim, env, compile=False)
    obs, device = env.reset(), str(agent.device)
    return {"plan_gflop": gflop(lambda: agent.act(obs, t0=False)), "update_gflop": gflop(lambda: agent.update(*batch)),
            "machine": machine(device)}  # fmt: skip


def rollout_seconds(agent: tdmpc.TDMPC2, obs, repeats: int) -> float:
    """Median time of a (num_samples x horizon) world-model rollout: dynamics and reward at (z, a), as in the planner's
    value(), at random actions."""
    m, cfg, device = agent.model, agent.cfg, str(agent.device)
    z = m.encode(torch.as_tensor(obs, device=device)).expand(cfg.num_samples, -1)  # (N, latent)
    actions = torch.rand(cfg.horizon, cfg.num_samples, agent.action_dim, device=device) * 2 - 1  # (H, N, A)

    @torch.no_grad()
    def rollout():
        zt = z
        with agent.autocast():
            for a in actions:
                m.reward_logits(zt, a)
                zt = m.next(zt, a)

    return ev.median_seconds(rollout, repeats, device, warmup=5)


def bench_row(cmd: BenchSpeed, size, name, family, num_experts, mlp_dim) -> dict:
    """eval.py speed's row (eval.agent_timings) of timed_agent, its peak memory, world-model steps/s and an env step, the
    FLOP columns and the rate; run it in a fresh process (peak memory is the process's)."""
    if cmd.threads:
        torch.set_num_threads(cmd.threads)
    device, env, rng = resolve_device(cmd.device), envs.make_env(cmd.task, 0), np.random.default_rng(0)
    torch.manual_seed(0)  # below: torch's lazy set-up, so that it is not counted as the variant's memory
    warm_up = dataclasses.replace(cmd, num_samples=8, compile=False)
    ev.speed_agent(warm_up, 1, family, 2, env, mlp_dim=16).act(env.reset(), t0=True)
    rss0, cuda = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, device.startswith("cuda")  # KiB on Linux
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    agent = timed_agent(cmd, size, family, num_experts, mlp_dim, env, cmd.compile)[0]
    row = {"model_size": size, "model": name} | ev.agent_timings(cmd, agent, env)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0
    row["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20 if cuda else peak_kib / 1024
    row["wm_steps_per_s"] = cmd.num_samples * agent.cfg.horizon / rollout_seconds(agent, env.reset(), cmd.repeats)
    row["env_s"] = ev.median_seconds(lambda: env.step(rng.uniform(-1, 1, env.action_dim)), cmd.repeats, device)
    row["agent_step_s"] = row["plan_s"] + row["update_s"] + row["env_s"]
    row |= flop_columns(cmd, size, family, num_experts, mlp_dim)
    return row | {"gflop_per_s": (row["plan_gflop"] + row["update_gflop"]) / (row["plan_s"] + row["update_s"])}


def matched_mlp_dim(cmd: BenchSpeed, size: int, obs_dim: int, action_dim: int) -> int:
    """The mlp_dim at which mlp dynamics + reward have the parameter count nearest PRISM K=match_k's two nets."""

    def count(family, width, k=cmd.match_k):
        model = tdmpc.WorldModel(tdmpc.AgentConfig(dynamics=family, num_experts=k, model_size=size, mlp_dim=width),
                                 obs_dim, action_dim)  # fmt: skip
        return prism.count_parameters(model.dynamics) + prism.count_parameters(model.reward)

    target, mlp = count("prism", cmd.mlp_dim), lambda width: count("mlp", width)
    lo, hi = 1, 2
    while mlp(hi) < target:  # the count grows with the width: double, then bisect
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        lo, hi = (lo, (lo + hi) // 2) if mlp((lo + hi) // 2) >= target else ((lo + hi) // 2, hi)
    return min((lo, hi), key=lambda width: abs(mlp(width) - target))


def interleaved_rows(cmd: BenchSpeed, variants: list[tuple]) -> list[dict]:
    """The variants of one size in this (fresh) process, one act() and one update() of each in turn, the order rotated
    every round; vs_mlp is the median over rounds of plan + update over the mlp's in the same round, with quartiles."""
    if cmd.threads:
        torch.set_num_threads(cmd.threads)
    device, env, rng = resolve_device(cmd.device), envs.make_env(cmd.task, 0), np.random.default_rng(0)
    sync, timed = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None), []
    for size, name, family, k, mlp_dim in variants:
        torch.manual_seed(0)
        agent, batch = timed_agent(cmd, size, family, k, mlp_dim, env, cmd.compile)
        obs = env.reset()
        calls = {"plan_s": lambda a=agent, o=obs: a.act(o, t0=False), "update_s": lambda a=agent, b=batch: a.update(*b)}
        for _ in range(5):  # warm-up, and compilation
            for call in calls.values():
                call()
        row = {"model_size": size, "model": name, "mlp_dim": agent.cfg.widths()["mlp"]}
        timed.append((row | flop_columns(cmd, size, family, k, mlp_dim), calls, {key: [] for key in calls}))
    for r in range(cmd.repeats):
        for i in range(len(timed)):
            for key, call in timed[(i + r) % len(timed)][1].items():
                sync()
                start = time.perf_counter()
                call()
                sync()
                timed[(i + r) % len(timed)][2][key].append(time.perf_counter() - start)
    env_s = ev.median_seconds(lambda: env.step(rng.uniform(-1, 1, env.action_dim)), cmd.repeats, device)
    mlp = next((times for row, _, times in timed if row["model"] == "mlp"), None)
    rows = []
    for row, _, times in timed:
        row |= {key: statistics.median(v) for key, v in times.items()} | {"env_s": env_s, "rounds": cmd.repeats}
        row |= {"plan_ms": row["plan_s"] * 1e3, "agent_step_s": row["plan_s"] + row["update_s"] + env_s}
        row["gflop_per_s"] = (row["plan_gflop"] + row["update_gflop"]) / (row["plan_s"] + row["update_s"])
        if mlp is not None:
            ratios = [(p + u) / (mp + mu) for p, u, mp, mu in zip(times["plan_s"], times["update_s"], mlp["plan_s"],
                                                                  mlp["update_s"])]  # fmt: skip
            row["vs_mlp"], (row["vs_mlp_q1"], _, row["vs_mlp_q3"]) = statistics.median(ratios), statistics.quantiles(ratios)
        rows.append(row | {"device": device, "threads": torch.get_num_threads(), "compile": cmd.compile,
                           "precision": cmd.precision, "interleaved": True})  # fmt: skip
    return rows


def official_row(cmd: BenchSpeed, size: int, env_s: float) -> dict:
    """Official TD-MPC2's plan and update at `size` (walker-run, its default planner and batch), timed by
    bench/official_tdmpc2.py in its own environment; its agent step adds our env step time (the same dm_control task)."""
    threads = str(cmd.threads or torch.get_num_threads())
    command = [cmd.official_python, str(HERE / "official_tdmpc2.py"), str(size), threads, str(cmd.repeats)]
    env = {**os.environ, "OFFICIAL_TDMPC2": str(cmd.official.resolve())}
    result = subprocess.run(command, capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    if result.returncode != 0:
        tail = (result.stderr.strip().splitlines() or ["no output"])[-1]
        raise UsageError(f"official TD-MPC2's harness failed at size {size} ({tail}); check --official and --official-python")
    timing = json.loads(result.stdout.strip().splitlines()[-1])
    plan_s, update_s = timing["plan_s"], timing["update_s"]
    return {"model_size": size, "model": "official TD-MPC2", "params": timing["params"], "plan_s": plan_s,
            "plan_ms": plan_s * 1e3, "plans_per_s": 1 / plan_s, "update_s": update_s, "env_s": env_s,
            "agent_step_s": plan_s + update_s + env_s, "device": "cpu", "machine": machine("cpu"), "threads": int(threads),
            "compile": False, "precision": "fp32"}  # fmt: skip


def sitting(cmd: BenchSpeed, variants: list[tuple], pool, turn: int) -> list[dict]:
    """Every variant in a fresh process, one at a time, each size's in an order rotated by `turn`, official right after
    them; rel_speed, vs_mlp and vs_official are ratios within this sitting."""
    rows = []
    for size in dict.fromkeys(v[0] for v in variants):
        group = [v for v in variants if v[0] == size]
        for variant in group[turn % len(group) :] + group[: turn % len(group)]:
            rows.append(pool.submit(bench_row, cmd, *variant).result())
            print(", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rows[-1].items()), flush=True)
        if cmd.official is not None:
            rows.append(official_row(cmd, size, statistics.median(r["env_s"] for r in rows if r["model_size"] == size)))
    official = {r["model_size"]: r["agent_step_s"] for r in rows if r["model"] == "official TD-MPC2"}
    for r in ev.with_rel_speed(rows):
        if official:
            r["vs_official"] = r["agent_step_s"] / official[r["model_size"]]
    return rows


def median_of_sittings(sittings: list[list[dict]]) -> list[dict]:
    """Rows merged per (size, model) in the first sitting's order: every float its median over the sittings."""
    keyed = [{(r["model_size"], r["model"]): r for r in rows} for rows in sittings]
    merged = []
    for key, first in keyed[0].items():
        same = [s[key] for s in keyed]
        merged.append({c: statistics.median(r[c] for r in same) if isinstance(v, float) else v for c, v in first.items()})
        merged[-1]["sittings"] = len(sittings)
    return merged


def check(cmd: BenchSpeed) -> None:
    ev.require_positive(repeats=cmd.repeats, sittings=cmd.sittings, num_samples=cmd.num_samples, iterations=cmd.iterations)
    if cmd.official is not None:
        if not (cmd.official / "tdmpc2.py").is_file():
            raise UsageError(f"--official {cmd.official} has no tdmpc2.py: give the tdmpc2/ directory of the checkout")
        if cmd.interleave or (cmd.num_samples, cmd.iterations) != (512, 6) or resolve_device(cmd.device) != "cpu":
            raise UsageError("--official times official's default planner on the CPU in its own process: drop "
                             "--interleave, keep --num-samples 512 --iterations 6, use --device cpu")  # fmt: skip
    if cmd.interleave and (cmd.sittings != 1 or cmd.repeats < 2):
        raise UsageError("--interleave alternates in one process (not --sittings) and needs --repeats >= 2 (quartiles)")


def main(cmd: BenchSpeed) -> None:
    check(cmd)
    env = envs.make_env(cmd.task, 0)
    variants = [(size, name, family, k, cmd.mlp_dim) for size, name, family, k in ev.speed_variants(cmd)]
    for size in cmd.sizes if cmd.match_k else []:
        width = matched_mlp_dim(cmd, size, env.obs_dim, env.action_dim)
        variants.append((size, f"mlp matched to prism K={cmd.match_k}", "mlp", 4, width))
    with fresh_processes() as pool:
        if cmd.interleave:
            rows = []
            for size in cmd.sizes:
                rows += pool.submit(interleaved_rows, cmd, [v for v in variants if v[0] == size]).result()
        else:
            sittings = [sitting(cmd, variants, pool, turn) for turn in range(cmd.sittings)]
            rows = sittings[0] if cmd.sittings == 1 else median_of_sittings(sittings)
    ev.write_csv(cmd.out, rows)
    columns = ["model_size", "model", "plan_ms", "update_s", "agent_step_s", "vs_mlp", "gflop_per_s", "peak_mem_mb"]
    ev.print_table(rows, columns + (["vs_mlp_q1", "vs_mlp_q3"] if cmd.interleave else ["rel_speed"])
                   + (["vs_official"] if cmd.official is not None else []))  # fmt: skip
    print(
        f"vs_mlp: plan + update / the mlp's; gflop_per_s: matmul GFLOP of plan + update / their time; peak_mem_mb: peak "
        f"CUDA memory allocated, or the growth of the process's peak RSS, over building, planning and updating -> {cmd.out}"
    )


if __name__ == "__main__":
    try:
        main(train.parse_cli(lambda: tyro.cli(BenchSpeed)))
    except UsageError as e:
        sys.exit(f"error: {e}")
