"""A grid of training runs (task x family x K x horizon x seed) on this machine's cores or as a Slurm job array
(submitit), and its aggregation: mean and IQM of the final returns with stratified-bootstrap 95% intervals, figures.

    python bench/sweep.py run --num-experts 2 4 --horizon 3 5 --dynamics prism mlp --seed 1 2 -- --steps 100000 --model-size 1
    python bench/sweep.py run --dry-run ...      # print every cell's train.py command
    python bench/sweep.py results --sweep-dir runs/sweep

Running the same `run` command again skips the finished cells and resumes the ones that stopped part-way.
"""

import concurrent.futures
import dataclasses
import itertools
import json
import os
import shlex
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import eval as ev  # noqa: E402
import prism  # noqa: E402
import train  # noqa: E402
from train import UsageError  # noqa: E402

# set by the sweep for each cell, so not accepted among the train.py flags after --
SWEEP_SET = ("--task", "--tasks", "--dynamics", "--num-experts", "--horizon", "--seed", "--run-dir", "--resume")


@dataclass
class Sweep:
    """Train every cell of a grid (the product of the lists; mlp cells ignore K) and aggregate the finished ones.
    Flags after -- go to every cell's train.py (e.g. -- --steps 100000 --model-size 1). Running the same command again
    skips the cells that finished and resumes the ones that stopped part-way."""

    task: list[str] = field(default_factory=lambda: ["walker-run"])
    """DMC tasks"""
    dynamics: list[prism.Family] = field(default_factory=lambda: ["prism"])
    """world-model families: prism, moe, mlp"""
    num_experts: list[int] = field(default_factory=lambda: [4])
    """expert counts K (prism and moe cells)"""
    horizon: list[int] = field(default_factory=lambda: [3])
    """planning and training horizons H"""
    seed: list[int] = field(default_factory=lambda: [1])
    """random seeds"""
    train_args: Annotated[list[str], tyro.conf.Positional, tyro.conf.arg(metavar="-- TRAIN.PY-FLAGS")] = field(
        default_factory=list
    )
    """train.py flags for every cell, after -- (see python train.py --help)"""
    sweep_dir: Path = Path("runs/sweep")
    """folder of the cells' run directories ({task}__{dynamics}-k{K}__h{H}__s{seed}), sweep.csv and the figures"""
    workers: int = 1
    """cells run at once on this machine, each with (CPU cores // workers) torch threads"""
    dry_run: bool = False
    """print the command of every cell and exit"""
    aggregate_only: bool = False
    """run nothing: aggregate the finished cells into sweep.csv and the figures (the same as `bench/sweep.py results`)"""
    fidelity: bool = False
    """also run `eval.py fidelity` on the finished cells of the first seed (one figure per task and horizon)"""
    slurm: bool = False
    """submit the unfinished cells as one Slurm job array through submitit instead of running them here"""
    executor: Literal["slurm", "local"] = "slurm"
    """with --slurm: slurm, or local (submitit's LocalExecutor runs the same job array on this machine; for tests)"""
    partition: str | None = None
    """with --slurm: Slurm partition (default: the cluster's)"""
    time: int = 1440
    """with --slurm: time limit per cell in minutes (a cell cut off is resumed by the next sweep)"""
    gpus_per_task: int = 1
    """with --slurm: GPUs per cell"""
    cpus_per_task: int = 4
    """with --slurm: CPU cores per cell (also its torch threads)"""
    mem_gb: int = 32
    """with --slurm: memory per cell in GB (the replay buffer holds all --steps)"""
    wait: bool = True
    """with --slurm: wait for the jobs and aggregate (--no-wait: submit and exit; aggregate later with --aggregate-only)"""


@dataclass(frozen=True)
class Cell:
    task: str
    dynamics: str
    num_experts: int | None  # None for mlp
    horizon: int
    seed: int
    run_dir: Path  # absolute, so that a cell runs the same from any working directory (submitit jobs)
    flags: tuple[str, ...]  # train.py flags, --threads included
    steps: int
    threads: int


def sweep_cells(sweep: Sweep) -> list[Cell]:
    """The grid, each cell checked as train.py checks a run: task x dynamics x K x horizon x seed, one cell without K per
    mlp combination. A mistake the user made in any cell is a UsageError before anything runs."""
    axes = {"task": sweep.task, "dynamics": sweep.dynamics, "num-experts": sweep.num_experts, "horizon": sweep.horizon}
    for name, values in {**axes, "seed": sweep.seed}.items():
        if not values:
            raise UsageError(f"--{name} needs at least one value")
    given = {flag.split("=")[0] for flag in sweep.train_args if flag.startswith("--")}
    for flag in SWEEP_SET:
        if flag in given:
            hint = "use --sweep-dir" if flag == "--run-dir" else "give it before -- (it takes a list)"
            raise UsageError(f"{flag} after -- is set by the sweep for each cell: {hint}")
    if sweep.workers < 1:
        raise UsageError(f"--workers must be at least 1 (got {sweep.workers})")
    # unknown flags fail as in train.py
    base = train.parse_cli(lambda: tyro.cli(train.Args, args=sweep.train_args, prog="train.py"))
    threads = base.threads or (sweep.cpus_per_task if sweep.slurm else max(1, len(os.sched_getaffinity(0)) // sweep.workers))
    cells = {}
    grid = itertools.product(*(dict.fromkeys(v) for v in (sweep.task, sweep.dynamics, sweep.num_experts, sweep.horizon)))
    for (task, dynamics, k, horizon), seed in itertools.product(grid, dict.fromkeys(sweep.seed)):
        k = None if dynamics == "mlp" else k
        agent = dataclasses.replace(
            base.agent, dynamics=dynamics, horizon=horizon, num_experts=base.agent.num_experts if k is None else k
        )
        train.check_args(train.with_task_defaults(dataclasses.replace(base, task=task, seed=seed, agent=agent)))
        family = dynamics if k is None else f"{dynamics}-k{k}"
        run_dir = sweep.sweep_dir.resolve() / f"{task}__{family}__h{horizon}__s{seed}"
        grid_flags = ["--task", task, "--dynamics", dynamics, *(["--num-experts", str(k)] if k is not None else [])]
        grid_flags += ["--horizon", str(horizon), "--seed", str(seed), "--run-dir", str(run_dir)]
        thread_flags = [] if base.threads else ["--threads", str(threads)]
        flags = (*grid_flags, *thread_flags, *sweep.train_args)
        cells[run_dir] = Cell(task, dynamics, k, horizon, seed, run_dir, flags, base.steps, threads)
    return list(cells.values())  # mlp cells repeated over K appear once


def cell_status(cell: Cell) -> str:
    """finished, resume (a checkpoint, the run not done) or start. A run's final evaluation (at >= --steps) is the last
    row it writes, after its last checkpoint, so eval.csv tells; no need to load a checkpoint that holds the buffer.
    A finished run whose checkpoint.pt was deleted (a clone keeps model.pt only) stays finished."""
    rows = (cell.run_dir / "eval.csv").read_text().splitlines()[1:] if (cell.run_dir / "eval.csv").is_file() else []
    ended = bool(rows) and int(rows[-1].split(",")[0]) >= cell.steps
    if ended and any((cell.run_dir / name).is_file() for name in ("checkpoint.pt", "model.pt")):
        return "finished"
    return "resume" if (cell.run_dir / "checkpoint.pt").is_file() else "start"


def cell_flags(cell: Cell, status: str) -> list[str]:
    return [*cell.flags, *(["--resume", str(cell.run_dir)] if status == "resume" else [])]


def run_cell(cell: Cell) -> int:
    """Start, resume or skip one cell: a train.py subprocess that logs to {run_dir}/sweep.log; returns its exit code.
    The local pool and every submitit job run this same function; it decides start or resume when it runs."""
    status = cell_status(cell)
    if status == "finished":
        return 0
    cell.run_dir.mkdir(parents=True, exist_ok=True)
    if status == "start":  # logs of an attempt that died before its first checkpoint would be appended to
        for name in ("config.json", "eval.csv", "train.csv"):
            (cell.run_dir / name).unlink(missing_ok=True)
    command = [sys.executable, str(ROOT / "train.py"), *cell_flags(cell, status)]
    # one OpenMP pool of `threads` per cell; PASSIVE: threads sleep at barriers instead of spinning on shared cores
    env = {**os.environ, "OMP_NUM_THREADS": str(cell.threads), "OMP_WAIT_POLICY": "PASSIVE"}
    with open(cell.run_dir / "sweep.log", "a") as log:
        log.write(f"# sweep {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()}: {status} {shlex.join(command)}\n")
        log.flush()
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.write(f"# sweep: pid {process.pid}\n")
        log.flush()
        return process.wait()


def exit_text(code: int) -> str:
    return f"killed by signal {-code}" if code < 0 else f"exit code {code}"


def run_pool(cells: list[Cell], workers: int):
    """(cell, exit code or failure text) as each finishes, `workers` cells at a time on this machine."""
    pool = concurrent.futures.ThreadPoolExecutor(workers)  # threads that wait on subprocesses
    try:
        futures = {pool.submit(run_cell, cell): cell for cell in cells}
        for future in concurrent.futures.as_completed(futures):
            yield futures[future], future.result()
    finally:  # Ctrl-C: start no further cells (the running ones got the SIGINT too and stop at once)
        pool.shutdown(cancel_futures=True)


def run_submitit(sweep: Sweep, cells: list[Cell]):
    """Submit one job array (one job per cell, each running run_cell); (cell, exit code or failure text) as each ends."""
    import submitit  # needed only with --slurm

    folder = sweep.sweep_dir / "submitit"
    if sweep.executor == "slurm" and not any(Path(p, "sbatch").is_file() for p in os.environ["PATH"].split(os.pathsep)):
        raise UsageError("--slurm: no sbatch on this machine; run the sweep on a Slurm login node, or add --executor local")
    executor = submitit.AutoExecutor(folder=folder, cluster=sweep.executor)
    executor.update_parameters(name="prism-sweep", timeout_min=sweep.time, nodes=1, tasks_per_node=1,
                               cpus_per_task=sweep.cpus_per_task, gpus_per_node=sweep.gpus_per_task, mem_gb=sweep.mem_gb,
                               slurm_partition=sweep.partition)  # fmt: skip
    jobs = executor.map_array(run_cell, cells)
    print(f"submitted {len(jobs)} jobs ({sweep.executor}: {jobs[0].job_id.split('_')[0]}, ...); submitit logs in {folder}")
    cell_of = {job.job_id: cell for job, cell in zip(jobs, cells)}
    for job in submitit.helpers.as_completed(jobs) if sweep.wait else []:
        error = job.exception()  # the job itself failed (time limit, node failure): not the cell's exit code
        yield cell_of[job.job_id], job.result() if error is None else f"job failed ({str(error).splitlines()[0]})"


def sweep_main(sweep: Sweep) -> int:
    """bench/sweep.py run: print, run (local pool or submitit) and aggregate the grid; exit code 1 if a cell failed."""
    cells = sweep_cells(sweep)
    status = {cell: cell_status(cell) for cell in cells}
    counts = {s: sum(v == s for v in status.values()) for s in ("start", "resume", "finished")}
    print(f"{len(cells)} cells in {sweep.sweep_dir}: {counts['start']} to start, {counts['resume']} to resume, "
          f"{counts['finished']} finished")  # fmt: skip
    if sweep.dry_run:
        for cell in cells:
            line = "python train.py " + shlex.join(cell_flags(cell, status[cell]))
            print(f"# finished: {line}" if status[cell] == "finished" else line)
        return 0
    pending, failed = [c for c in cells if status[c] != "finished"], []
    if pending and not sweep.aggregate_only:
        results = run_submitit(sweep, pending) if sweep.slurm else run_pool(pending, sweep.workers)
        try:
            for i, (cell, outcome) in enumerate(results, 1):
                if outcome == 0:
                    print(f"[{i}/{len(pending)}] finished {cell.run_dir.name}", flush=True)
                else:
                    failed.append(cell)
                    why = exit_text(outcome) if isinstance(outcome, int) else outcome
                    print(f"[{i}/{len(pending)}] FAILED {cell.run_dir.name}: {why}; log {cell.run_dir / 'sweep.log'}", flush=True)
        except KeyboardInterrupt:
            print("interrupted: rerun the same command to resume the cells from their checkpoints", file=sys.stderr)
            return 130
        if sweep.slurm and not sweep.wait:
            return 0
    run_sweep_results(SweepResults(sweep.sweep_dir, sweep.fidelity))  # sweep.csv, cells.csv, figures
    if failed:
        names = ", ".join(c.run_dir.name for c in failed)
        print(f"error: {len(failed)} of {len(pending)} cells failed ({names}); see the logs, fix, and rerun the same "
              "command to resume", file=sys.stderr)  # fmt: skip
        return 1
    return 0


@dataclass
class SweepResults:
    """Aggregate a sweep: the final return of every finished run under --sweep-dir; mean and IQM with 95%
    stratified bootstrap CIs per dynamics x K x horizon (tasks pooled) in sweep.csv, each run in cells.csv, and the
    figures return_vs_k.png, return_vs_horizon.png and curves.png. bench/sweep.py run does this when its cells end."""

    sweep_dir: Path = Path("runs/sweep")
    """folder of the run directories (bench/sweep.py run --sweep-dir); the outputs are written there"""
    fidelity: bool = False
    """also run `fidelity` on the finished runs of the first seed (one figure per task and horizon, in fidelity/)"""


@dataclass(frozen=True)
class SweepRun:
    run_dir: Path
    task: str
    dynamics: str
    num_experts: int | str  # "" for mlp
    horizon: int
    seed: int


def finished_runs(sweep_dir: Path) -> list[SweepRun]:
    """The run directories under sweep_dir whose final evaluation (at >= their --steps) is in eval.csv."""
    done = []
    logged = [p for p in Path(sweep_dir).iterdir() if (p / "config.json").is_file() and (p / "eval.csv").is_file()]
    for run_dir in sorted(logged):
        config, curve = json.loads((run_dir / "config.json").read_text()), ev.read_curve(run_dir / "eval.csv")
        if config.get("tasks") or not curve or max(curve) < config["steps"]:
            continue  # multi-task runs are not sweep cells; a run that has not finished is not counted
        a = config["agent"]
        k = a["num_experts"] if a["dynamics"] != "mlp" else ""
        done.append(SweepRun(run_dir, config["task"], a["dynamics"], k, a["horizon"], config["seed"]))
    return done


def weights_file(run_dir: Path) -> Path:
    """model.pt (weights only, written at a run's end), else the run's checkpoint.pt."""
    return run_dir / "model.pt" if (run_dir / "model.pt").is_file() else run_dir / "checkpoint.pt"


def iqm(x: np.ndarray) -> np.ndarray:
    """Interquartile mean over the last axis: the mean of the middle 50% (rliable's IQM, scipy's trim_mean(x, 0.25))."""
    cut = x.shape[-1] // 4
    return np.sort(x, axis=-1)[..., cut : x.shape[-1] - cut].mean(-1)


def stratified_bootstrap(scores: dict[str, np.ndarray], resamples: int = 2000, seed: int = 0) -> dict[str, float]:
    """Mean and IQM of the pooled final returns, each with a 95% percentile CI from resampling the seeds of each task
    (stratified by task, as rliable; a plain bootstrap over seeds with one task)."""
    rng = np.random.default_rng(seed)
    samples = np.concatenate([x[rng.integers(0, len(x), (resamples, len(x)))] for x in scores.values()], axis=1)  # (B, N)
    pooled, out = np.concatenate(list(scores.values())), {}
    for name, statistic in (("mean", lambda x: x.mean(-1)), ("iqm", iqm)):
        low, high = np.percentile(statistic(samples), [2.5, 97.5])
        out |= {name: float(statistic(pooled)), f"{name}_lo": float(low), f"{name}_hi": float(high)}
    return out


def run_sweep_results(cmd: SweepResults) -> None:
    if not Path(cmd.sweep_dir).is_dir():
        raise UsageError(f"--sweep-dir {cmd.sweep_dir} is not a directory: give the --sweep-dir of a bench/sweep.py run")
    done = finished_runs(cmd.sweep_dir)
    print(f"aggregating {len(done)} finished runs in {cmd.sweep_dir}")
    if not done:
        return
    curves = {r: ev.read_curve(r.run_dir / "eval.csv") for r in done}  # step -> [reward]
    final = {r: curve[max(curve)][0] for r, curve in curves.items()}  # the final evaluation
    groups: dict[tuple, dict[str, list[float]]] = {}  # (dynamics, K, horizon) -> task -> final return of each seed
    for r in done:
        groups.setdefault((r.dynamics, r.num_experts, r.horizon), {}).setdefault(r.task, []).append(final[r])
    rows = []
    for (dynamics, k, horizon), by_task in sorted(groups.items(), key=lambda g: (g[0][0], str(g[0][1]), g[0][2])):
        stats = stratified_bootstrap({task: np.array(v) for task, v in by_task.items()})
        runs = sum(map(len, by_task.values()))
        rows.append(dict(dynamics=dynamics, num_experts=k, horizon=horizon, tasks=len(by_task), runs=runs) | stats)
    ev.write_csv(cmd.sweep_dir / "sweep.csv", rows)
    cell_rows = [{"run": r.run_dir.name, **dataclasses.asdict(r), "final_return": final[r]} for r in done]
    ev.write_csv(cmd.sweep_dir / "cells.csv", [{k: v for k, v in row.items() if k != "run_dir"} for row in cell_rows])
    ev.print_table(rows, list(rows[0]))
    sweep_figures(cmd.sweep_dir, rows, curves)
    if cmd.fidelity:
        sweep_fidelity(cmd.sweep_dir, done)


def errorbar_iqm(ax, x: str, rows: list[dict], **style) -> None:
    """IQM of the final return against rows' column x, with its 95% CI as error bars."""
    y, low, high = (np.array([r[k] for r in rows]) for k in ("iqm", "iqm_lo", "iqm_hi"))
    ax.errorbar([r[x] for r in rows], y, [y - low, high - y], capsize=3, **style)


def sweep_figures(out: Path, rows: list[dict], curves: dict[SweepRun, dict[int, list[float]]]) -> None:
    """return_vs_k.png, return_vs_horizon.png (sweep.csv's IQM and CI) and curves.png (eval.csv, a panel per group)."""
    plt = ev.pyplot()
    horizons, families = sorted({r["horizon"] for r in rows}), dict.fromkeys((r["dynamics"], r["num_experts"]) for r in rows)
    fig_k, ax_k = plt.subplots(figsize=(6, 4))  # a line per family (prism, moe) and horizon; mlp a horizontal band
    for i, h in enumerate(horizons):
        for dynamics, fmt in (("prism", "-o"), ("moe", "--s")):
            line = [r for r in rows if (r["dynamics"], r["horizon"]) == (dynamics, h)]
            if line:
                errorbar_iqm(ax_k, "num_experts", line, fmt=fmt, color=f"C{i}", label=f"{dynamics} H={h}")
        for r in (r for r in rows if (r["dynamics"], r["horizon"]) == ("mlp", h)):
            ax_k.axhline(r["iqm"], color=f"C{i}", ls=":", label=f"mlp H={h}")
            ax_k.axhspan(r["iqm_lo"], r["iqm_hi"], color=f"C{i}", alpha=0.1)
    ax_k.set(xlabel="experts K", xticks=sorted({r["num_experts"] for r in rows if r["num_experts"] != ""}))
    fig_h, ax_h = plt.subplots(figsize=(6, 4))  # a line per family and K
    for dynamics, k in families:
        line = [r for r in rows if (r["dynamics"], r["num_experts"]) == (dynamics, k)]
        errorbar_iqm(ax_h, "horizon", line, fmt="-o", label=dynamics + (f" K={k}" if k != "" else ""))
    ax_h.set(xlabel="horizon H", xticks=horizons)
    for fig, ax, name in ((fig_k, ax_k, "return_vs_k.png"), (fig_h, ax_h, "return_vs_horizon.png")):
        ax.set(ylabel="final return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.text(0.01, 0.01, "IQM over seeds (tasks pooled) and 95% stratified bootstrap CI", fontsize=6, color="gray")
        ev.save_figure(fig, out / name)
    groups = list(dict.fromkeys((r.dynamics, r.num_experts, r.horizon) for r in curves))
    columns, lines = min(4, len(groups)), -(-len(groups) // 4)
    fig, axes = plt.subplots(lines, columns, figsize=(3.5 * columns, 2.8 * lines), squeeze=False, sharey=True)
    for ax, (dynamics, k, h) in zip(axes.flat, groups):
        for run in (r for r in curves if (r.dynamics, r.num_experts, r.horizon) == (dynamics, k, h)):
            curve = curves[run]
            ax.plot(list(curve), [v[0] for v in curve.values()], marker="o", ms=2, label=f"{run.task} s{run.seed}")
        ax.set_title(dynamics + (f" K={k}" if k != "" else "") + f" H={h}", fontsize=9)
        ax.set(xlabel="environment steps", ylabel="episode return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in axes.flat[len(groups) :]:
        ax.set_visible(False)
    ev.save_figure(fig, out / "curves.png")
    print(f"wrote {out}/: sweep.csv, cells.csv, return_vs_k.png, return_vs_horizon.png, curves.png")


def sweep_fidelity(sweep_dir: Path, done: list[SweepRun]) -> None:
    """`fidelity` on the finished runs of the first seed, one figure per task and horizon (its lines: families and K)."""
    for task, horizon in dict.fromkeys((r.task, r.horizon) for r in done):
        picked = [r for r in done if (r.task, r.horizon) == (task, horizon)]
        first_seed = min(r.seed for r in picked)
        checkpoints = [weights_file(r.run_dir) for r in picked if r.seed == first_seed]
        ev.run_fidelity(ev.Fidelity(checkpoints, out=sweep_dir / "fidelity" / f"{task}__h{horizon}"))


def cli(argv: list[str]) -> int:
    """bench/sweep.py run ... | results ...; errors a user can fix become one line and exit code 2."""
    commands = {"run": (Sweep, sweep_main), "results": (SweepResults, run_sweep_results)}
    if argv[:1] not in [[k] for k in commands]:
        usage = "usage: bench/sweep.py run [FLAGS] [-- TRAIN.PY-FLAGS] | results --sweep-dir DIR (--help for either)"
        print(usage, file=sys.stderr)
        return 2
    cls, fn = commands[argv[0]]
    try:
        code = fn(train.parse_cli(lambda: tyro.cli(cls, args=argv[1:], prog=f"bench/sweep.py {argv[0]}")))
        return code or 0
    except (UsageError, train.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli(sys.argv[1:]))
