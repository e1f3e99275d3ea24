"""Online training of TD-MPC2 with a PRISM world model on DeepMind Control tasks (paper §IV; TD-MPC2's loop).

    python train.py --task walker-run --num-experts 4
    python train.py --task cartpole-swingup --model-size 1 --steps 100000
    python train.py --tasks walker --model-size 1 --steps 300000   # multi-task: walker-stand, -walk, -run
    python train.py --resume runs/walker-run__prism-k4__s1

Writes runs/{run_name}/: config.json, eval.csv (step,reward,seed; env steps), train.csv, checkpoint.pt (resume; not for
git: mostly the replay buffer) and, at the end, model.pt (weights only). Every step flag counts environment steps.

Reading order: Args; prepare() (effective config, run directory); build() (seeding, device, envs, agent, buffer);
checkpoints; Logs; evaluate(), the one evaluation loop (eval.py uses it too); Progress and Stop (the terminal, Ctrl-C);
learn() (the updates owed at an agent step); main(), one loop over episodes and agent steps with plain counters.

Multi-task (--tasks, TD-MPC2's recipe): one agent and one buffer; episode e collects task e % num_tasks; observations are
zero-padded to the largest task's, actions masked to each task's own. eval.csv gains a task column and eval_summary.csv
holds step,score,seed and each task's return (score: the mean return / 1000, the paper's 0-1 scale).
"""

import contextlib
import csv
import dataclasses
import errno
import fcntl
import io
import json
import os
import resource
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro
from tqdm import tqdm

import envs
import prism
import tdmpc
from tdmpc import UsageError

ACTION_REPEAT = 2
# flags that define the experiment: a resumed run must keep them
STRUCTURAL = ("task", "tasks", "seed", "buffer_size", "seed_steps", "episode_length", *tdmpc.AgentConfig.__dataclass_fields__)


@dataclass
class Args:
    task: str | None = None
    """DMC task, TD-MPC2's names (walker-run, cartpole-swingup, cup-catch, ...; see envs.TASKS); default walker-run"""
    tasks: list[str] | None = None
    """multi-task training on 2 or more tasks instead of --task: names and/or named sets (mt30, walker, cheetah, cartpole)"""
    steps: int = 1_000_000
    """total environment steps"""
    seed: int = 1
    """random seed (torch, numpy, environment)"""
    run_dir: str | None = None
    """output directory (default runs/{task}__{dynamics}-k{K}__s{seed}; multi-task: the set's name or mt{N} for task)"""
    resume: str | None = None
    """continue the run in this directory from its checkpoint (flags not given are taken from its config.json)"""
    device: str = "auto"
    """torch device: auto (CUDA if present), cpu, cuda, cuda:1, ..."""
    threads: int = 0
    """torch CPU threads (0: torch's default); use 1 for runs that share the machine"""
    compile: bool = False
    """torch.compile the planner, the world-model loss and the policy loss (TDMPC2.compile; opt-in, eager is the reference)"""
    precision: tdmpc.Precision = "fp32"
    """bf16: matmuls in bfloat16 under torch.autocast, the rest float32 (opt-in; fast only with bf16 units: recent GPUs,
    CPUs with AMX)"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project: str = "prism-wm"
    """W&B project when --track"""
    save_video: bool = False
    """write an MP4 of the first evaluation episode at each evaluation"""
    eval_freq: int = 10_000
    """evaluate every this many environment steps"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    checkpoint_freq: int = 10_000
    """save checkpoint.pt every this many environment steps (at episode ends) and at the end"""
    log_freq: int = 1000
    """write a train.csv row every this many environment steps"""
    seed_steps: int | None = None
    """env steps of random actions before learning (default max(1000, 5 x episode length) agent steps; multi-task: whole
    rounds of the task cycle)"""
    episode_length: int = 500
    """agent steps per episode: 500 is DMC's 1000 env steps at action repeat 2, as in every published curve"""
    skip_nonfinite: bool = False
    """skip an update whose loss, gradient or gate weights are NaN/inf (and count it) instead of stopping the run"""
    buffer_size: int | None = None
    """replay capacity in environment steps (default: --steps, so nothing is overwritten)"""
    preset: Literal["small"] | None = None
    """small: the CPU settings of the committed runs (width 128, latent 64, MPPI 64 samples x 2 iterations, batch 64; 100k
    env steps, 3 evaluation episodes; walker-run in about 1 h on one core); flags given explicitly win"""
    agent: Annotated[tdmpc.AgentConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=tdmpc.AgentConfig)


PRESETS = {  # name -> (Args settings, AgentConfig settings)
    "small": (
        dict(steps=100_000, eval_episodes=3),
        dict(model_size=1, mlp_dim=128, enc_dim=128, latent_dim=64, num_samples=64, iterations=2, num_elites=16,
             num_pi_trajs=8, batch_size=64),
    )
}  # fmt: skip


def apply_preset(args: "Args") -> "Args":
    """Set the preset's settings wherever the command line (or a resumed run's config) left the default."""
    if args.preset is None:
        return args
    run, agent = PRESETS[args.preset]
    defaults, agent_defaults = Args(), tdmpc.AgentConfig()
    run = {k: v for k, v in run.items() if getattr(args, k) == getattr(defaults, k)}
    agent = {k: v for k, v in agent.items() if getattr(args.agent, k) == getattr(agent_defaults, k)}
    return dataclasses.replace(args, **run, agent=dataclasses.replace(args.agent, **agent))


class NumericalFault(Exception):
    """A NaN/inf in a loss, gradient or gate weight: printed as one line, exit code 3, the last checkpoint is kept."""


def expand_tasks(tasks: list[str] | None) -> list[str] | None:
    """--tasks with named sets (envs.TASK_SETS) replaced by their tasks; unknown and repeated tasks are errors."""
    if tasks is None:
        return None
    expanded = [t for name in tasks for t in envs.TASK_SETS.get(name, [name])]
    for task in expanded:
        try:
            envs.check_task(task)
        except ValueError as e:
            raise UsageError(f"--tasks: {e}; named sets: {', '.join(envs.TASK_SETS)}") from None
    repeated = sorted({t for t in expanded if expanded.count(t) > 1})
    if repeated:
        raise UsageError(f"--tasks lists {', '.join(repeated)} more than once (named sets count too): give each task once")
    if len(expanded) < 2:
        raise UsageError(f"--tasks needs at least 2 tasks (got {', '.join(expanded)}): use --task for single-task training")
    return expanded


def set_name(tasks: list[str]) -> str:
    """A multi-task run's name: its named set (envs.TASK_SETS), else mt{number of tasks}."""
    return next((k for k, v in envs.TASK_SETS.items() if v == tasks), f"mt{len(tasks)}")


def describe(tasks: list[str]) -> str:
    """A multi-task run's tasks in a message: its name and the tasks (abbreviated beyond 4)."""
    return f"{set_name(tasks)} ({', '.join(tasks) if len(tasks) <= 4 else ', '.join(tasks[:3]) + ', ...'})"


def check_args(args: Args) -> None:
    a = args.agent
    if args.task is not None and args.tasks is not None:
        raise UsageError(f"give --task (one task) or --tasks (several), not both (got --task {args.task} and --tasks)")
    try:
        if args.tasks is None:
            envs.check_task(args.task)
    except ValueError as e:
        raise UsageError(str(e)) from None
    widths = a.widths()  # string and model-size flags are Literal types: tyro has checked them
    expert_dim, latent_dim = widths["expert"], widths["latent"]
    if latent_dim % a.simnorm_dim:
        raise UsageError(f"--latent-dim {latent_dim} must be a multiple of --simnorm-dim {a.simnorm_dim}")
    if a.dynamics != "mlp" and not 1 <= a.num_experts <= expert_dim:
        raise UsageError(f"--num-experts {a.num_experts} must be between 1 and the expert width {expert_dim} "
                         "(raise --expert-dim)")
    if a.dynamics != "mlp" and not 0 <= a.gate_top_k <= a.num_experts:
        raise UsageError(f"--gate-top-k {a.gate_top_k} must be between 0 (dense) and --num-experts {a.num_experts}")
    if a.gate_balance < 0 or a.gate_balance_warmup < 0:
        raise UsageError(f"--gate-balance and --gate-balance-warmup must be >= 0 (got {a.gate_balance}, "
                         f"{a.gate_balance_warmup})")
    positive = [(args, "steps eval_freq eval_episodes checkpoint_freq log_freq"),
                (a, "horizon batch_size num_samples iterations num_elites lr gs_eps tau_start tau_end temperature min_std")]
    for config, names in positive:
        for name in names.split():
            if not getattr(config, name) > 0:
                raise UsageError(f"--{name.replace('_', '-')} must be positive (got {getattr(config, name)})")
    if a.num_elites > a.num_samples - a.num_pi_trajs or a.num_pi_trajs < 0:
        raise UsageError(f"need 0 <= --num-pi-trajs and --num-elites <= --num-samples - --num-pi-trajs (got {a.num_elites}, "
                         f"{a.num_samples}, {a.num_pi_trajs})")  # fmt: skip
    if not a.horizon < args.episode_length <= envs.EPISODE_ENV_STEPS // ACTION_REPEAT:
        raise UsageError(f"--episode-length {args.episode_length} must be between --horizon + 1 ({a.horizon + 1}) and "
                         f"{envs.EPISODE_ENV_STEPS // ACTION_REPEAT}")  # fmt: skip
    if args.seed_steps is not None and args.seed_steps < 0:
        raise UsageError(f"--seed-steps must be >= 0 (got {args.seed_steps})")
    if args.buffer_size is not None and args.buffer_size < args.steps:
        raise UsageError(f"--buffer-size {args.buffer_size} is smaller than --steps {args.steps}: the buffer does not "
                         "overwrite")


def lock_run_dir(run_dir: Path):
    """An exclusive flock on run_dir/.lock, so that two train.py processes never write one run; the kernel releases it
    when the process exits, kill -9 included. Returns the open file, which must stay referenced."""
    f = open(run_dir / ".lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        owner = f.read().strip() or "another process"
        f.close()
        raise UsageError(f"{run_dir} is in use by a running train.py ({owner}): wait for it to end or stop it") from None
    f.seek(0), f.truncate(), f.write(f"pid {os.getpid()} on {socket.gethostname()}"), f.flush()
    return f


def resolve_resume(args: Args) -> Args:
    """Effective config of a resumed run: its config.json, with flags given on this command line that are not structural."""
    run_dir = Path(args.resume)
    if not (run_dir / "config.json").is_file() or not (run_dir / "checkpoint.pt").is_file():
        raise UsageError(f"--resume {run_dir}: no config.json and checkpoint.pt there; give the directory of a run started "
                         "by train.py")
    saved = json.loads((run_dir / "config.json").read_text())
    flat = lambda d: {**{k: v for k, v in d.items() if k != "agent"}, **d["agent"]}  # noqa: E731
    default, given = flat(dataclasses.asdict(Args())), flat(dataclasses.asdict(args))
    merged = {**default, **flat(saved)}
    if given["tasks"] is not None and merged.get("tasks") is None:
        raise UsageError(f"--resume {run_dir} holds a single-task run ({merged['task']}), not a multi-task one: drop --tasks")
    if given["task"] is not None and merged.get("tasks") is not None:
        raise UsageError(f"--resume {run_dir} holds a multi-task run on {describe(merged['tasks'])}, not --task "
                         f"{given['task']}")
    for name, value in given.items():
        if name in ("resume", "run_dir") or value == default[name] or value == merged.get(name):
            continue
        if name in STRUCTURAL:
            flag = f"--{name.replace('_', '-')}"
            raise UsageError(f"--resume {run_dir} holds a run with {flag} {merged.get(name)}, not {value}: drop the flag or "
                             "start a new run")  # fmt: skip
        merged[name] = value
    agent_fields = tdmpc.AgentConfig.__dataclass_fields__
    top = {k: v for k, v in merged.items() if k in default and k not in agent_fields}
    agent = tdmpc.AgentConfig(**{k: merged[k] for k in agent_fields})
    return dataclasses.replace(Args(**{**top, "agent": agent}), resume=str(run_dir), run_dir=str(run_dir))


def truncate_csv(path: Path, max_step: int) -> None:
    """Drop rows logged after the checkpoint (they will be produced again by the resumed run)."""
    if path.exists():
        lines = path.read_text().splitlines(keepends=True)
        path.write_text("".join(lines[:1] + [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= max_step]))


class CSVLog:
    """Append-only CSV with a fixed header, flushed each row so a crash loses nothing already written."""

    def __init__(self, path: Path, header: list[str]):
        old = None
        if path.is_file() and path.stat().st_size:  # the header only, not the whole log
            with open(path) as f:
                old = f.readline().rstrip("\n").split(",")
        if old is not None and old != header:
            raise UsageError(f"{path} has the columns of another version of train.py: start a new run (another --run-dir)")
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=header, extrasaction="ignore")
        if old is None:
            self.writer.writeheader()

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()


TRAIN_FIELDS = ("step agent_step episode episode_reward sps rss_mb skipped_updates consistency_loss reward_loss value_loss "
                "pi_loss pi_entropy grad_norm q_scale tau latent_var latent_rank identity_ratio gate_entropy gate_routing "
                "ortho_error expert_load_max reward_gate_entropy reward_gate_routing reward_expert_load_max").split()


def prepare(args: Args) -> tuple[Args, Path, str]:
    """The effective config (resume, default task, preset, task embedding size), checked; the run name and directory."""
    args = dataclasses.replace(args, tasks=expand_tasks(args.tasks))
    if args.resume:
        args = resolve_resume(args)
    if args.tasks is None and args.task is None:
        args = dataclasses.replace(args, task="walker-run")  # the default task
    args = apply_preset(args)
    check_args(args)
    if args.tasks and args.agent.task_dim is None:  # TD-MPC2: 96, and 64 for mt30 at model sizes 5-48
        mt30 = sorted(args.tasks) == sorted(envs.MT30) and args.agent.model_size >= 5
        args = dataclasses.replace(args, agent=dataclasses.replace(args.agent, task_dim=64 if mt30 else 96))
    run_name = f"{set_name(args.tasks) if args.tasks else args.task}__{args.agent.family()}__s{args.seed}"
    run_dir = Path(args.run_dir or f"runs/{run_name}")
    if not args.resume and (run_dir / "checkpoint.pt").exists():
        raise UsageError(f"{run_dir} already holds a run: pass --resume {run_dir} to continue it, or choose another --run-dir")
    logs = [] if args.resume else [name for name in ("eval.csv", "train.csv") if (run_dir / name).is_file()]
    if logs:  # a finished run (a clone keeps no checkpoint.pt) or one that died before its first checkpoint
        raise UsageError(f"{run_dir} holds another run's {' and '.join(logs)} but no checkpoint.pt to resume: choose "
                         "another --run-dir, or delete the directory to start it over (a new run would append to them)")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / ".write_test").touch(), (run_dir / ".write_test").unlink()
    except OSError as e:
        raise UsageError(f"cannot write to run directory {run_dir} ({e.strerror}): choose another --run-dir") from None
    return args, run_dir, run_name


@dataclass
class Run:
    """What a training run is made of, set up once by build(); the loop's counters live in main(). Steps: agent steps."""

    args: Args
    run_dir: Path
    task_names: list[str]
    train_envs: list
    eval_envs: list
    agent: tdmpc.TDMPC2
    buffer: tdmpc.ReplayBuffer
    np_rng: np.random.Generator
    task_action_dims: list[int]  # each task's own action size (multi-task: the rest is padding)
    episode_length: int  # the longest task's
    seed_steps: int  # of random actions
    total_steps: int
    multitask: bool


def build(args: Args, run_dir: Path) -> Run:
    """Seeding, device, environments (multi-task: padded to the largest observation and action), agent, replay buffer;
    prints what was built."""
    np_rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = tdmpc.resolve_device(args.device)
    if warning := tdmpc.bf16_warning(device, args.precision):
        print(warning, file=sys.stderr)
    if device == "cpu" and args.preset is None:
        print("note: no GPU here: the default model plans ~2 agent steps/s on a 2-core CPU (its first evaluation, 10 "
              "episodes, takes ~40 min); --preset small trains the CPU settings of the committed runs, walker-run in about "
              "an hour")  # fmt: skip
    cfg, task_names = args.agent, args.tasks or [args.task]
    train_envs = envs.make_envs(task_names, args.seed, args.episode_length)
    eval_envs = envs.make_envs(task_names, args.seed + 10_000, args.episode_length)
    obs_dim, action_dim = train_envs[0].obs_dim, train_envs[0].action_dim
    task_action_dims = [getattr(e, "env", e).action_dim for e in train_envs]
    action_masks = [[1.0] * d + [0.0] * (action_dim - d) for d in task_action_dims]  # (num_tasks, action_dim)
    episode_length = max(e.episode_length for e in train_envs)
    seed_steps = (args.seed_steps // ACTION_REPEAT) if args.seed_steps is not None else max(1000, 5 * episode_length)
    if args.seed_steps is None and args.tasks:  # whole rounds of the task cycle: the same number of random episodes each
        cycle = episode_length * len(task_names)
        seed_steps = -(-seed_steps // cycle) * cycle
    capacity = (args.buffer_size or args.steps) // ACTION_REPEAT + episode_length
    lengths = tuple(e.episode_length for e in train_envs)  # per-task discounts
    agent = tdmpc.TDMPC2(cfg, obs_dim, action_dim, len(task_names), action_masks, lengths, device, args.precision)
    buffer = tdmpc.ReplayBuffer(capacity, obs_dim, action_dim, cfg.horizon, episode_length, seed=args.seed)
    if args.compile:
        agent.compile()
    m = agent.model
    tasks_text = f"{describe(task_names)}, obs {obs_dim}, action {action_dim}, task dim {cfg.task_dim}" if args.tasks else ""
    print(f"{tasks_text or args.task} | {cfg.describe()} | size {cfg.model_size} | device {device} | run dir {run_dir}")
    counts = {"encoder": m.encoder, "dynamics": m.dynamics, "reward": m.reward, "policy": m.pi, "Q ensemble": m.qs}
    sizes = ", ".join(f"{k} {prism.count_parameters(v) / 1e6:.3f}M" for k, v in counts.items())
    print(f"parameters: {sizes}, total {prism.count_parameters(m) - prism.count_parameters(m.target_qs):,}")
    print(f"replay buffer: {buffer.nbytes / 1e6:.1f} MB for capacity {capacity:,} transitions ({buffer.nbytes / capacity:.0f} "
          f"MB per 1M transitions = 2M env steps); {seed_steps * ACTION_REPEAT} seed env steps")  # fmt: skip
    return Run(args, run_dir, task_names, train_envs, eval_envs, agent, buffer, np_rng, task_action_dims, episode_length,
               seed_steps, args.steps // ACTION_REPEAT, args.tasks is not None)  # fmt: skip


def save_checkpoint(run: Run, step: int, episode: int, skipped: int) -> None:
    """checkpoint.pt at an episode end: agent, buffer, counters and every RNG state, so a resumed run is bit-identical."""
    env_states = [e.get_rng_state() for e in run.train_envs]
    eval_states = [e.get_rng_state() for e in run.eval_envs]
    rng = {"numpy": run.np_rng.bit_generator.state, "torch": torch.get_rng_state(),
           "env": env_states if run.multitask else env_states[0],  # single-task: one dict, as before multi-task existed
           "eval_env": eval_states if run.multitask else eval_states[0]}  # fmt: skip
    state = {"config": dataclasses.asdict(run.args), "agent": run.agent.state_dict(), "buffer": run.buffer.state_dict(),
             "step": step, "episode": episode, "skipped_updates": skipped, "rng": rng}  # fmt: skip
    tdmpc.save_checkpoint(state, run.run_dir / "checkpoint.pt")


def restore(run: Run) -> tuple[int, int, int]:
    """Load checkpoint.pt into the run (it must match the config); drop CSV rows logged after it. Returns the counters
    (agent step, episode, skipped updates); the episode counter is also the round-robin position over the tasks."""
    ckpt = tdmpc.load_checkpoint(run.run_dir / "checkpoint.pt", config=dataclasses.asdict(run.args))
    run.agent.load_state_dict(ckpt["agent"])
    run.buffer.load_state_dict(ckpt["buffer"])
    run.np_rng.bit_generator.state = ckpt["rng"]["numpy"]
    torch.set_rng_state(ckpt["rng"]["torch"])
    for key, task_envs in (("env", run.train_envs), ("eval_env", run.eval_envs)):
        states = ckpt["rng"][key] if run.multitask else [ckpt["rng"][key]]
        for env, state in zip(task_envs, states, strict=True):
            env.set_rng_state(state)
    step = ckpt["step"]
    # train.csv rows up to the checkpoint were logged before it; the evaluation at its step comes after it
    for name, last in (("train.csv", 0), ("eval.csv", 1), ("eval_summary.csv", 1)):
        truncate_csv(run.run_dir / name, step * ACTION_REPEAT - last)
    print(f"resumed at env step {step * ACTION_REPEAT} (episode {ckpt['episode']}, {run.buffer.num_steps} transitions in "
          "the buffer)")
    return step, ckpt["episode"], ckpt.get("skipped_updates", 0)


class Logs:
    """The run's outputs: eval.csv, eval_summary.csv (multi-task), train.csv and W&B; and the sums of the update metrics
    since the last train.csv row (detached tensors: read once per row, not once per update)."""

    def __init__(self, run: Run, run_name: str):
        args, self.task_names, self.multitask, d = run.args, run.task_names, run.multitask, run.run_dir
        self.eval = CSVLog(d / "eval.csv", ["step", "reward", "seed"] + ["task"] * self.multitask)
        self.summary = CSVLog(d / "eval_summary.csv", ["step", "score", "seed", *self.task_names]) if self.multitask else None
        gate_fields = [f"gate_entropy/{t}" for t in self.task_names] if self.multitask and args.agent.dynamics != "mlp" else []
        self.train = CSVLog(d / "train.csv", TRAIN_FIELDS + gate_fields)
        self.wandb, self.sums, self.count = None, {}, 0
        if args.track:
            import wandb  # optional dependency

            self.wandb = wandb
            wandb.init(project=args.wandb_project, name=run_name, config=dataclasses.asdict(args), resume="allow", id=run_name)

    def add(self, metrics: dict) -> None:
        for k, v in metrics.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.count += 1

    def write_train(self, row: dict) -> None:
        """One train.csv row: the given fields, the metric means since the last row, the per-task gate entropies."""
        sums = self.sums
        if "task_samples" in sums:  # per-task gate entropy: mean over that task's samples in the logged updates
            samples, entropy = sums["task_samples"].tolist(), sums["task_gate_entropy_sum"].tolist()
            row |= {f"gate_entropy/{t}": f"{h / n:.6g}" for t, h, n in zip(self.task_names, entropy, samples) if n}
        row |= {k: f"{float(v) / max(self.count, 1):.6g}" for k, v in sums.items() if not k.startswith("task_")}
        self.train.write(row)
        if self.wandb:
            charts = ("episode_reward", "sps", "tau")
            self.wandb.log({("charts/" if k in charts else "losses/") + k: float(v) for k, v in row.items() if k != "step"},
                           step=row["step"])  # fmt: skip
        self.sums, self.count = {}, 0

    def write_eval(self, env_step: int, seed: int, means: list[float], returns: list[float], final: bool) -> None:
        """eval.csv rows (one per task), eval_summary.csv (multi-task), a progress line, W&B."""
        for name, mean in zip(self.task_names, means):
            self.eval.write({"step": env_step, "reward": f"{mean:.2f}", "seed": seed, "task": name})
        score, end = float(np.mean(means)) / envs.EPISODE_ENV_STEPS, " (final)" if final else ""  # DMC returns <= 1000
        if self.multitask:
            returns_text = {t: f"{r:.2f}" for t, r in zip(self.task_names, means)}
            self.summary.write({"step": env_step, "score": f"{score:.4f}", "seed": seed, **returns_text})
            shown = ", ".join(f"{t} {r:.0f}" for t, r in zip(self.task_names, means))
            say(f"eval  step {env_step:>8} | score {score:.3f}" + (f" | {shown}" if len(means) <= 8 else "") + end)
        else:
            say(f"eval  step {env_step:>8} | return {means[0]:7.1f} +- {np.std(returns):5.1f}{end}")
        if self.wandb:
            per_task = {f"eval/episode_reward/{t}": r for t, r in zip(self.task_names, means)} if self.multitask else {}
            self.wandb.log({"eval/episode_reward": np.mean(means), "eval/score": score, **per_task}, step=env_step)

    def close(self) -> None:
        if self.wandb:
            self.wandb.finish()


def evaluate(agent: tdmpc.TDMPC2, env: envs.DMCEnv, episodes: int, task: int | None = None, video_path: Path | None = None,
             record: list | None = None, push: tuple[int, int, np.ndarray] | None = None, log=None,
             on_step=None) -> list[float]:  # fmt: skip
    """Returns of `episodes` episodes with the planner in eval mode (no exploration noise); optionally an MP4 of the first.

    record: a list that receives one dict per episode: obs (L+1, O), action (L, A), reward (L,) and contacts (L, C) (the
    contacts at obs_t). push: (first agent step, agent steps, world-frame force (3,) in N) on the root body, every episode.
    log: called with a line as each episode ends; on_step: called after every agent step (train.py's evaluation bar)."""
    returns, start = [], time.perf_counter()
    for i in range(episodes):
        obs, done, t, ret, frames = env.reset(), False, 0, 0.0, []
        trajectory = {"obs": [obs], "action": [], "reward": [], "contacts": []}
        while not done:
            if video_path is not None and i == 0:
                frames.append(env.render())
            if push is not None and t in (push[0], push[0] + push[1]):
                env.push(push[2] if t == push[0] else np.zeros(3))
            if record is not None:
                trajectory["contacts"].append(env.contacts())
            action = agent.act(obs, t0=t == 0, eval_mode=True, task=task)
            obs, reward, done, _ = env.step(action)
            ret, t = ret + reward, t + 1
            if on_step is not None:
                on_step()
            for key, value in zip(("obs", "action", "reward"), (obs, action, reward)):
                trajectory[key].append(value)
        returns.append(ret)
        if log is not None:
            log(f"  eval episode {i + 1}/{episodes}: return {ret:7.1f} ({time.perf_counter() - start:.0f} s)")
        if record is not None:
            record.append({k: np.array(v, dtype=bool if k == "contacts" else np.float32) for k, v in trajectory.items()})
        if frames:
            write_video(frames, Path(video_path))
    return returns


def write_video(frames: list[np.ndarray], path: Path, fps: int = 30) -> None:
    import imageio  # needed only for videos

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, fps=fps, macro_block_size=1)


def rss_mb() -> float:
    """Resident memory of this process in MB (train.csv's rss_mb; flat over a run unless something leaks)."""
    if sys.platform != "linux":
        return 0.0
    return int(Path("/proc/self/statm").read_text().split()[1]) * resource.getpagesize() / 2**20


def parse_cli(parse):
    """Run a tyro parse, with tyro's boxed usage error (bad choice, bad value, unknown flag) cut to one line on stderr
    and exit code 2, as every other error of ours. --help is untouched (it goes to stdout)."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return parse()
    except SystemExit as e:
        text = captured.getvalue()
        lines = [line.strip().strip("│|╭╮╰╯").strip() for line in text.splitlines() if line.strip()]
        if e.code in (0, None) or not lines:
            sys.stderr.write(text)
            raise
        blocks = [[]]  # the box's sections between its rules (─ on a terminal, - when captured); line 0 is its title
        for inner in filter(None, lines[1:]):
            if set(inner) <= {"─", "-"}:
                blocks += [[]] if blocks[-1] else []
            else:
                blocks[-1].append(inner)
        message = " ".join(blocks[0])
        for block in blocks[1:]:
            if block and block[0].startswith("Perhaps you meant"):
                message += "; perhaps you meant " + ", ".join(b.split()[0] for b in block[1:] if b.startswith("-"))
        hint = next((b[-1] for b in blocks if b and b[-1].startswith("For full helptext")), "")
        print(f"error: {message}" + (f" ({hint[0].lower() + hint[1:]})" if hint else ""), file=sys.stderr)
        raise SystemExit(2) from None


def evaluate_tasks(run: Run, step: int, logs: Logs, final: bool = False) -> None:
    """--eval-episodes episodes of every task with the planner in eval mode, each printed as it ends, under a bar of agent
    steps on a terminal (an evaluation of the default model on a CPU takes minutes)."""
    env_step, means, returns = step * ACTION_REPEAT, [], []
    total = run.args.eval_episodes * sum(e.episode_length for e in run.eval_envs)
    with tqdm(total=total, desc=f"eval at env step {env_step}", unit="step", leave=False, disable=None, position=1) as bar:
        for i, (name, env) in enumerate(zip(run.task_names, run.eval_envs)):
            video = None
            if run.args.save_video and not final:
                video = run.run_dir / "videos" / (f"step{env_step}_{name}.mp4" if run.multitask else f"step{env_step}.mp4")
            task = i if run.multitask else None
            returns = evaluate(run.agent, env, run.args.eval_episodes, task, video, log=say, on_step=bar.update)
            means.append(float(np.mean(returns)))
    logs.write_eval(env_step, run.args.seed, means, returns, final)


def say(line: str) -> None:
    """Print a line above the progress bar (plain print when there is none), flushed for logs and pipes."""
    tqdm.write(line)
    sys.stdout.flush()


class Progress:
    """A tqdm bar over env steps (on a terminal only) and a line per episode with SPS and an ETA measured after the seed
    phase (random actions and no updates: it runs many times faster and would promise far too early an end)."""

    def __init__(self, run: Run, step: int):
        self.run, self.origin = run, None  # origin: (time, agent step) at the first episode end after pretraining
        self.bar = tqdm(total=run.args.steps, initial=step * ACTION_REPEAT, unit="env step", disable=None,
                        dynamic_ncols=True, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")  # fmt: skip

    def episode_end(self, step: int, episode: int, task: str, episode_return: float, sps: float) -> None:
        now = time.time()
        if self.origin is None and step > self.run.seed_steps:
            self.origin = (now, step)
        eta = "after pretraining"
        if self.origin is not None and step > self.origin[1]:
            eta = f"{(self.run.total_steps - step) * (now - self.origin[0]) / (step - self.origin[1]) / 3600:5.2f} h"
        self.bar.set_postfix_str(f"SPS {sps:.1f}, ETA {eta}", refresh=False)
        say(f"train step {step * ACTION_REPEAT:>8}/{self.run.args.steps} (agent {step}) | episode {episode}{task} | "
            f"return {episode_return:7.1f} | SPS {sps:5.1f} | ETA {eta}")  # fmt: skip


class Stop:
    """Ctrl-C / SIGTERM. The first asks the loop to stop after the current agent step (or update, inside the pretraining
    burst): it keeps the partial episode, saves and exits 130. A second one, or one during an evaluation, stops at once;
    an abandoned evaluation leaves the agent as it was at the last episode end, so it is saved as it is."""

    def __init__(self):
        self.requested, self.in_eval = False, False
        signal.signal(signal.SIGINT, self.handle), signal.signal(signal.SIGTERM, self.handle)

    def handle(self, signum, frame):
        if self.requested or self.in_eval:
            raise KeyboardInterrupt
        self.requested = True


def learn(run: Run, owed: int, skipped: int, stop: Stop, logs: Logs, env_step: int) -> int:
    """The updates owed at this agent step: all seed steps at once when the seed phase ends (pretraining), then one per
    agent step. A stop request ends the burst within an update; the resumed run then owes (and does) the rest. Returns
    the count of non-finite updates skipped (--skip-nonfinite); without that flag one stops the run (exit 3)."""
    for _ in range(owed):
        if stop.requested:
            break
        batch = run.buffer.sample(run.args.agent.batch_size, run.agent.device)  # obs, action, reward, task
        try:
            logs.add(run.agent.update(*(batch if run.multitask else batch[:3])))
        except tdmpc.NonFiniteError as e:
            if not run.args.skip_nonfinite:
                raise NumericalFault(f"{e} (env step {env_step}); the last good checkpoint {run.run_dir / 'checkpoint.pt'} "
                                     "is kept (or rerun with --skip-nonfinite)") from None  # fmt: skip
            skipped += 1
            say(f"skipped update at env step {env_step}: {e}")
    return skipped


def main(args: Args) -> None:
    args, run_dir, run_name = prepare(args)
    lock = lock_run_dir(run_dir)  # held until this process ends, however it ends  # noqa: F841
    run = build(args, run_dir)
    agent, buffer, AR = run.agent, run.buffer, ACTION_REPEAT
    step, episode, skipped = restore(run) if args.resume else (0, 0, 0)  # agent steps, episodes, skipped updates
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
    logs, stop, progress, saved = Logs(run, run_name), Stop(), Progress(run, step), False
    last_log_step, last_time = step, time.time()
    try:
        while step < run.total_steps and not stop.requested:
            # evaluate at the first episode end at or after each multiple of --eval-freq
            if step * AR % args.eval_freq < run.episode_length * AR or step == 0:
                stop.in_eval = True
                evaluate_tasks(run, step, logs)
                stop.in_eval = False
            i = episode % len(run.task_names)  # round-robin over the tasks, episode by episode
            env, task = run.train_envs[i], (i if run.multitask else None)
            obs, done, t0 = env.reset(), False, True
            ep_obs, ep_action, ep_reward = [obs], [], []
            while not done and not stop.requested and step < run.total_steps:  # the last episode may be cut at --steps
                if step < run.seed_steps:  # random in the task's own dimensions, 0 in the padded ones
                    action = envs.pad(run.np_rng.uniform(-1, 1, run.task_action_dims[i]).astype(np.float32), env.action_dim)
                else:
                    action = agent.act(obs, t0=t0, task=task)  # masked by the planner
                obs, reward, done, _ = env.step(action)
                ep_obs.append(obs), ep_action.append(action), ep_reward.append(reward)
                step, t0 = step + 1, False
                progress.bar.update(AR)
                if done:  # store the episode before this step's updates (pretraining then sees every seed episode)
                    buffer.add(np.stack(ep_obs), np.stack(ep_action), np.array(ep_reward, np.float32), task=i)
                if step >= run.seed_steps and buffer.num_starts > 0:
                    skipped = learn(run, step - agent.num_updates - skipped, skipped, stop, logs, step * AR)
            if not done and ep_action:  # interrupted: keep the partial episode as a truncated one (like a time limit)
                buffer.add(np.stack(ep_obs), np.stack(ep_action), np.array(ep_reward, np.float32), task=i)
            episode += 1

            # logging and checkpoints, at episode ends
            now = time.time()
            sps = (step - last_log_step) * AR / max(now - last_time, 1e-9)
            if (step - last_log_step) * AR >= args.log_freq or step >= run.total_steps:
                row = {"step": step * AR, "agent_step": step, "episode": episode, "episode_reward": f"{sum(ep_reward):.2f}"}
                logs.write_train(row | {"sps": f"{sps:.2f}", "rss_mb": f"{rss_mb():.1f}", "skipped_updates": skipped})
                last_log_step, last_time = step, now
            if step * AR % args.checkpoint_freq < run.episode_length * AR or step >= run.total_steps:
                save_checkpoint(run, step, episode, skipped)
            progress.episode_end(step, episode, f" ({run.task_names[i]})" if run.multitask else "", sum(ep_reward), sps)
        if stop.requested:
            save_checkpoint(run, step, episode, skipped)
            saved = True
            raise KeyboardInterrupt
        evaluate_tasks(run, step, logs, final=True)
        weights = {"config": dataclasses.asdict(args), "agent": agent.weights(), "step": step}
        tdmpc.save_checkpoint(weights, run_dir / "model.pt")  # weights only: what eval.py's analyses load
    except KeyboardInterrupt:
        if stop.in_eval and not stop.requested:  # abandoned evaluation: the agent is as at the last episode end
            save_checkpoint(run, step, episode, skipped)
            saved = True
        progress.bar.close()  # before the message, which the bar's redraw would overwrite
        kept = "checkpoint saved" if saved else "stopped at once, the last checkpoint is kept"
        resume = f"python train.py --resume {run_dir}"
        print(f"interrupted at env step {step * AR}, {kept}; continue with: {resume}", file=sys.stderr)
        sys.exit(130)
    finally:
        progress.bar.close()
        logs.close()


def cli(argv: list[str]) -> int:
    """The command line: train, and turn the errors a user can fix into one line and an exit code."""
    try:
        main(parse_cli(lambda: tyro.cli(Args, args=argv, prog="train.py")))
        return 0
    except (UsageError, tdmpc.CheckpointError, NumericalFault) as e:
        print(f"error: {e}", file=sys.stderr)
        return 3 if isinstance(e, NumericalFault) else 2
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        print(f"error: disk full while writing the checkpoint or logs ({e.strerror}); the previous checkpoint is intact: "
              "free space and continue with --resume", file=sys.stderr)  # fmt: skip
        return 2


if __name__ == "__main__":
    sys.exit(cli(sys.argv[1:]))
