"""TD-MPC2 (Hansen et al., 2024) with a PRISM world model: networks, losses, update, MPPI planner, replay buffer,
evaluation.

The algorithm and its hyperparameters are TD-MPC2's official defaults; only the dynamics and reward networks change,
to one of the families of prism.py (paper §IV: "replacing only monolithic dynamics and reward models"). Multi-task
support follows TD-MPC2: a learned task embedding fed to every component and per-task action masks.

    python -c "import numpy, tdmpc; print(tdmpc.TDMPC2(tdmpc.AgentConfig(model_size=1), 5, 1).act(numpy.zeros(5), t0=True))"
"""

import copy
import dataclasses
import time
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import prism

# model size -> (encoder width, mlp width, latent dim, number of Qs), TD-MPC2's presets
MODEL_SIZES = {1: (256, 384, 128, 2), 5: (256, 512, 512, 5), 19: (1024, 1024, 768, 5), 48: (1792, 1792, 768, 5)}
ENCODER_LAYERS = {1: 1, 5: 1, 19: 2, 48: 3}  # hidden layers of the encoder (TD-MPC2: max(num_enc_layers - 1, 1))
PolicyUpdate = Literal["tdmpc2", "imagined", "imagined-return"]
Precision = Literal["fp32", "bf16"]  # bf16: matmuls under torch.autocast; normalisations, softmaxes and losses in float32
POLICY_UPDATES = get_args(PolicyUpdate)


@dataclasses.dataclass(kw_only=True)
class AgentConfig:
    """TD-MPC2 + PRISM hyperparameters (defaults: official TD-MPC2, PRISM K=4): TD-MPC2's first, then the block's."""

    model_size: Literal[1, 5, 19, 48] = 5  # TD-MPC2 model-size preset: 1, 5, 19 or 48 (million parameters, roughly)
    mlp_dim: int | None = None  # override the preset's mlp width (e.g. a capacity-matched mlp baseline)
    enc_dim: int | None = None  # override the preset's encoder width
    latent_dim: int | None = None  # override the preset's latent size (a multiple of --simnorm-dim)
    horizon: int = 3  # planning and training horizon H
    batch_size: int = 256  # update batch size (sub-trajectories of horizon+1 observations)
    lr: float = 3e-4  # learning rate (the encoder uses 0.3x)
    num_samples: int = 512  # MPPI samples per iteration
    num_elites: int = 64  # MPPI elites
    num_pi_trajs: int = 24  # MPPI trajectories proposed by the policy prior
    iterations: int = 6  # MPPI iterations (+2 when the action dimension is 20 or more)
    temperature: float = 0.5  # MPPI temperature
    min_std: float = 0.05  # MPPI minimum std
    max_std: float = 2.0  # MPPI maximum (initial) std
    rho: float = 0.5  # temporal weight of the losses over the horizon
    consistency_coef: float = 20.0  # weight of the latent consistency loss
    reward_coef: float = 0.1  # weight of the reward loss
    value_coef: float = 0.1  # weight of the value (Q) loss
    entropy_coef: float = 1e-4  # weight of the policy prior's entropy bonus
    grad_clip: float = 20.0  # gradient-norm clip of the world-model and the policy updates
    polyak: float = 0.01  # target-Q Polyak coefficient
    num_bins: int = 101  # two-hot bins for reward and value regression (symlog space)
    vmin: float = -10.0  # lower end of the two-hot support (symlog space)
    vmax: float = 10.0  # upper end of the two-hot support (symlog space)
    simnorm_dim: int = 8  # group size of the latent's SimNorm
    task_dim: int | None = None
    """task embedding size in multi-task training (default 96; train.py uses 64 for mt30 at model sizes 5-48)"""
    dropout: float = 0.01  # dropout on the first Q layer
    policy_update: PolicyUpdate = "tdmpc2"
    """policy prior objective: tdmpc2 (TD-MPC2's, on the data's latents), imagined (Algorithm 1: -(1/H) sum_j Q/scale +
    entropy along an H-step model rollout of pi) or imagined-return (PWM-style: model rewards plus a terminal Q)"""
    mpc: bool = True  # plan with MPPI (--no-mpc: act from the policy prior alone, the PWM setting)
    episodic: bool = False
    """TD-MPC2's episodic mode, for tasks that terminate (train.py switches it on for them): a termination head (binary
    cross-entropy on terminal transitions), TD targets masked by 1 - terminal, MPPI returns cut at predicted terminations"""
    termination_coef: float = 1.0  # weight of the termination loss (episodic)
    absorbing_terminals: bool = True
    """episodic: store horizon - 1 absorbing transitions after each terminal state, so that training meets it at every
    rollout step (--no-absorbing-terminals: official TD-MPC2's layout, the terminal state at a slice's last step only)"""

    # PRISM (paper §III-B): the world-model family, its experts and its gate
    dynamics: prism.Family = "prism"
    """world-model family for dynamics and reward: prism (orthogonal MoE), moe (no Gram-Schmidt), mlp (TD-MPC2)"""
    num_experts: int = 4  # K, the number of experts (prism and moe only)
    expert_dim: int | None = None  # expert width h (default mlp_dim // 2, which keeps PRISM K=4 near the MLP's parameter count)
    gs_eps: float = 1e-6  # eps of the stabilised Gram-Schmidt, Eq. 5
    residual: prism.Residual = "none"
    """prism/moe dynamics ending: none (SimNorm(LayerNorm(y)), TD-MPC2's), log (SimNorm(log z + y)), linear (SimNorm(z + y))"""
    mixture: prism.Mixture = "layernorm"
    """what the prism/moe output head reads: layernorm (LayerNorm(m), norm ~sqrt(h)) or unit (m itself, ||m|| <= 1)"""
    tau_start: float = 1.0  # gate temperature at the first update
    tau_end: float = 0.5  # gate temperature after --tau-decay-updates updates
    tau_decay_updates: int = 100_000  # number of gradient updates over which the gate temperature anneals linearly

    def widths(self) -> dict[str, int]:
        """The sizes this config builds (the preset's, overridden by the flags): enc, mlp, latent, expert, num_q, task."""
        enc, mlp, latent, num_q = MODEL_SIZES[self.model_size]
        mlp = self.mlp_dim or mlp
        widths = dict(enc=self.enc_dim or enc, mlp=mlp, latent=self.latent_dim or latent, expert=self.expert_dim or mlp // 2)
        return widths | dict(num_q=num_q, task=self.task_dim or 96)


def symlog(x):
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x):
    return torch.sign(x) * (torch.exp(torch.abs(x)) - 1)


def two_hot(x: torch.Tensor, vmin: float, vmax: float, num_bins: int) -> torch.Tensor:
    """Scalars x (..., 1) -> soft two-hot targets (..., num_bins) over symlog space in [vmin, vmax]."""
    bin_size = (vmax - vmin) / (num_bins - 1)
    pos = (symlog(x).clamp(vmin, vmax) - vmin) / bin_size  # (..., 1), in [0, num_bins - 1]
    lower = pos.nan_to_num(0.0).floor().clamp(0, num_bins - 2)  # a NaN target stays NaN in offset (and in the loss)
    offset = pos - lower
    target = torch.zeros(*x.shape[:-1], num_bins, device=x.device, dtype=x.dtype)
    target.scatter_(-1, lower.long(), 1 - offset)
    return target.scatter_add_(-1, lower.long() + 1, offset)


def two_hot_inv(logits: torch.Tensor, vmin: float, vmax: float, num_bins: int) -> torch.Tensor:
    """Logits (..., num_bins) -> expected scalar (..., 1), the inverse of two_hot on its support."""
    bins = torch.linspace(vmin, vmax, num_bins, device=logits.device)
    return symexp((F.softmax(logits.float(), dim=-1) * bins).sum(-1, keepdim=True))


def soft_ce(logits, target, vmin, vmax, num_bins):
    """Cross-entropy between predicted logits (..., num_bins) and the two-hot encoding of target (..., 1)."""
    return -(two_hot(target, vmin, vmax, num_bins) * F.log_softmax(logits.float(), dim=-1)).sum(-1, keepdim=True)


class RunningScale(nn.Module):
    """Running 5-95 percentile range of Q (floor 1, Polyak rate 0.01), which normalises the policy loss."""

    def __init__(self, rate: float = 0.01):
        super().__init__()
        self.rate = rate
        self.register_buffer("value", torch.ones(()))

    @torch.no_grad()
    def update(self, q):
        lo, hi = torch.quantile(q.detach().float().flatten(), torch.tensor([0.05, 0.95], device=q.device))
        new = torch.lerp(self.value, (hi - lo).clamp(min=1.0), self.rate)  # the floor applies to the range, before Polyak
        self.value.copy_(torch.where(torch.isfinite(new), new, self.value))  # a NaN batch (a skipped step) leaves it


# gate options that lost their experiments (RESULTS.md section 3): their default, and the last commit that has them
LOST_OPTIONS = {"gate": ("linear", "71cc956"), "gate_top_k": (0, "71cc956"), "tau_schedule": ("linear", "71cc956")}
LOST_OPTIONS |= {"gate_objective": ("none", "fa16d36"), "gate_input": ("latent", "fa16d36")}


def agent_config(saved: dict) -> AgentConfig:
    """The AgentConfig of a saved run (config.json's "agent"): missing fields take their default, unknown keys are dropped.
    A gated run that used an option which lost its experiments (RESULTS.md section 3) is a ValueError naming the commit."""
    lost = {k: commit for k, (default, commit) in LOST_OPTIONS.items() if saved.get(k, default) != default}
    if lost and saved.get("dynamics") != "mlp":
        used, commit = ", ".join(f"{k}={saved[k]}" for k in lost), list(lost.values())[-1]  # the later commit has all
        raise ValueError(f"this run used {used}, removed after commit {commit}: analyse it there (git checkout {commit})")
    fields = {f.name for f in dataclasses.fields(AgentConfig)}
    return AgentConfig(**{k: v for k, v in saved.items() if k in fields})


class WorldModel(nn.Module):
    """Encoder, dynamics, reward (one prism.py family), tanh-Gaussian policy prior, Q ensemble and target Qs."""

    def __init__(self, cfg: AgentConfig, obs_dim: int, action_dim: int, num_tasks: int = 1, action_masks=None):
        super().__init__()
        sizes = cfg.widths()
        enc_dim, mlp_dim, latent_dim, expert_dim, num_q = (sizes[k] for k in ("enc", "mlp", "latent", "expert", "num_q"))
        self.latent_dim, self.action_dim, self.num_q = latent_dim, action_dim, num_q
        self.multitask = num_tasks > 1
        task_dim = sizes["task"] if self.multitask else 0
        if self.multitask:
            self.task_emb = nn.Embedding(num_tasks, task_dim, max_norm=1.0)
        if action_masks is None:
            action_masks = torch.ones(num_tasks, action_dim)
        self.register_buffer("action_masks", torch.as_tensor(action_masks, dtype=torch.float32))  # (num_tasks, action_dim)
        self.bins = (cfg.vmin, cfg.vmax, cfg.num_bins)
        self.log_std_min, self.log_std_max = -10.0, 2.0
        enc_hidden = [enc_dim] * ENCODER_LAYERS[cfg.model_size]
        self.encoder = prism.mlp(obs_dim + task_dim, enc_hidden, latent_dim, act=prism.SimNorm(cfg.simnorm_dim))
        xa_dim = latent_dim + action_dim + task_dim
        block = dict(mlp_dim=mlp_dim, num_experts=cfg.num_experts, expert_dim=expert_dim, eps=cfg.gs_eps, mixture=cfg.mixture)
        head = prism.make_head(cfg.dynamics, xa_dim, latent_dim, **block)
        self.dynamics = prism.Dynamics(head, cfg.simnorm_dim, cfg.residual)
        self.reward = prism.make_head(cfg.dynamics, xa_dim, cfg.num_bins, **block)
        self.pi = prism.mlp(latent_dim + task_dim, [mlp_dim, mlp_dim], 2 * action_dim)
        if cfg.episodic:  # the logit of "z is a terminal state" (TD-MPC2's termination head)
            self.termination = prism.mlp(latent_dim + task_dim, [mlp_dim, mlp_dim], 1)
        q1 = prism.StackedLinear(num_q, xa_dim, mlp_dim, dropout=cfg.dropout)  # Q ensemble: num_q members stacked per layer
        q2 = prism.StackedLinear(num_q, mlp_dim, mlp_dim)
        self.qs = nn.ModuleList([q1, q2, prism.StackedLinear(num_q, mlp_dim, cfg.num_bins, normed=False)])
        self.apply(prism.init_weights)
        if self.multitask:  # TD-MPC2: task embeddings start uniform in +-0.02
            nn.init.uniform_(self.task_emb.weight, -0.02, 0.02)
        prism.zero_last_layer(self.reward)
        nn.init.zeros_(self.qs[-1].weight)
        self.target_qs = copy.deepcopy(self.qs).requires_grad_(False)

    def train(self, mode: bool = True):
        """Set the mode of all but the target Qs, kept in eval mode as in TD-MPC2: dropout would randomise the TD target."""
        super().train(mode)
        self.target_qs.train(False)
        return self

    def moe_blocks(self) -> list[prism.PrismBlock]:
        return [m for m in (self.dynamics.head, self.reward) if isinstance(m, prism.PrismBlock)]

    def with_task(self, x, task):
        """Append the task embedding e_task (multi-task only); task is a (N,) long tensor broadcast over x's leading dims."""
        if not self.multitask:
            return x
        e = self.task_emb(task)  # (N, task_dim)
        return torch.cat([x, e.expand(*x.shape[:-1], e.shape[-1])], dim=-1)

    def encode(self, obs, task=None):
        return self.encoder(self.with_task(obs, task))

    def next(self, z, a, task=None, diagnostics=False):
        return self.dynamics(z, self.with_task(torch.cat([z, a], -1), task), diagnostics=diagnostics)

    def reward_logits(self, z, a, task=None, diagnostics=False):
        x = self.with_task(torch.cat([z, a], -1), task)
        if diagnostics:  # (logits, the MoE's diagnostics or {} for the mlp)
            return self.reward(x, diagnostics=True) if isinstance(self.reward, prism.PrismBlock) else (self.reward(x), {})
        return self.reward(x)

    def terminal_logit(self, z, task=None):
        """The termination head's logit (..., 1) that z is a terminal state (episodic only)."""
        return self.termination(self.with_task(z, task)).float()

    def policy(self, z, task=None):
        """Tanh-Gaussian prior: returns (action, mean action, entropy), masked per task. The entropy is TD-MPC2's scaled
        one, -(action_dim x log N(pre-tanh sample; mean, std)) with the task's own action_dim, without the tanh correction."""
        mean, log_std = self.pi(self.with_task(z, task)).float().chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(log_std) + 1)
        eps = torch.randn_like(mean)
        if self.multitask:
            mask = self.action_masks[task].expand_as(mean)
            mean, log_std, eps = mean * mask, log_std * mask, eps * mask
        else:
            mask = torch.ones_like(mean)
        action = mean + eps * log_std.exp()
        log_prob = ((-0.5 * eps.pow(2) - log_std - 0.5 * np.log(2 * np.pi)) * mask).sum(-1, keepdim=True)  # (..., 1)
        entropy = -log_prob * mask.sum(-1, keepdim=True)
        return torch.tanh(action), torch.tanh(mean), entropy

    def q(self, z, a, task=None, kind="all", target=False, detach=False):
        """Q ensemble. kind='all': logits (num_q, ..., num_bins); 'min' / 'avg': of 2 random members, as a scalar (..., 1)."""
        x = self.with_task(torch.cat([z, a], -1), task)
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        # 2 random members: the first two of a random order (argsort of uniforms; inductor mis-compiles randperm(2)[:2])
        idx = None if kind == "all" else torch.rand(self.num_q, device=x.device).argsort()[:2]
        for layer in self.target_qs if target else self.qs:
            x = layer(x, idx=idx, detach=detach)
        logits = x.view(x.shape[0], *lead, -1)  # (members, ..., num_bins)
        if kind == "all":
            return logits
        q1, q2 = two_hot_inv(logits, *self.bins).unbind(0)
        return torch.min(q1, q2) if kind == "min" else (q1 + q2) / 2


@torch.no_grad()
def effective_rank(z: torch.Tensor) -> torch.Tensor:
    """exp(H(p)) of a batch z (B, L) centred over B, p its normalised singular values: 1 for a line, L for a ball. They come
    from the eigenvalues of the smaller Gram matrix (cheaper than svdvals), in float64 so that squaring loses no digits."""
    with torch.autocast(z.device.type, enabled=False):
        x = (z - z.mean(0)).double()
        s = torch.linalg.eigvalsh(x @ x.T if x.shape[0] < x.shape[1] else x.T @ x).clamp_min(0).sqrt()
        p = s / (s.sum() + 1e-12)
        return torch.exp(-(p * torch.log(p + 1e-12)).sum()).to(z.dtype)


@torch.no_grad()
def latent_health(z: torch.Tensor, next_z: torch.Tensor, consistency: torch.Tensor, rho: torch.Tensor) -> dict:
    """Latent statistics of one batch, z (B, L) the encoded first observations, next_z (H, B, L) the consistency targets:
    latent_var (variance over the batch, mean over features) and identity_ratio, the consistency loss over that of
    predicting z_t+1 = z_t (rho-weighted alike): near 1 when the latent barely moves. (The latent's effective_rank, an
    eigensolve with a host sync, is taken at log time from TDMPC2.latents.)"""
    prev = torch.cat([z.unsqueeze(0), next_z[:-1]])  # (H, B, L): z_t for each target z_t+1
    identity = (rho * (next_z - prev).pow(2).mean(dim=(1, 2))).sum() / len(rho)
    identity_ratio = consistency / (identity + 1e-12)
    return {"latent_var": z.var(0).mean(), "identity_ratio": identity_ratio}


# the update's outputs whose NaN/inf stops it, and how the error names them
FINITE_CHECKS = {"consistency_loss": "consistency loss", "reward_loss": "reward loss", "value_loss": "value loss"}
FINITE_CHECKS |= {"gate_entropy": "gate weights"}


OPTIMISER_KEYS = ("optim", "pi_optim")  # the parts of TDMPC2.state_dict() that model.pt leaves out


def cpu_has_bf16_units() -> bool:
    """Whether oneDNN finds bf16 arithmetic on this CPU (x86: AVX512-BF16 or AMX; Arm: the BF16 extension)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def precision_warning(device, precision: str) -> str | None:
    """A one-line warning for bf16 precision on a CPU without bf16 units (torch falls back to a slow matmul), else None."""
    if precision != "bf16" or torch.device(device).type != "cpu" or cpu_has_bf16_units():
        return None
    slow = "its matmuls fall back to a reference kernel, an agent step ~15x slower than float32"
    return f"warning: bf16 precision on a CPU without bf16 units (AVX512-BF16 / AMX): {slow}; use fp32 precision here"


class NonFiniteError(RuntimeError):
    """A loss, gradient or gate weight became NaN or inf; the update that produced it was not applied."""


class TDMPC2:
    """TD-MPC2 agent: act() plans with MPPI in latent space, update() trains the world model and the policy prior."""

    def __init__(
        self,
        cfg: AgentConfig,
        obs_dim,
        action_dim,
        num_tasks=1,
        action_masks=None,
        episode_lengths=(500,),
        device="cpu",
        precision="fp32",
    ):
        if precision not in get_args(Precision):
            raise ValueError(f"unknown precision {precision!r}; choose one of {', '.join(get_args(Precision))}")
        self.cfg, self.device, self.precision = cfg, torch.device(device), precision
        self.model = WorldModel(cfg, obs_dim, action_dim, num_tasks, action_masks).to(self.device).eval()  # update() trains
        self.action_dim, self.iterations = action_dim, cfg.iterations + 2 * (action_dim >= 20)
        m = self.model
        rest = [p for n, p in m.named_parameters() if not n.startswith(("encoder.", "pi.", "target_qs."))]
        groups = [{"params": m.encoder.parameters(), "lr": cfg.lr * 0.3}, {"params": rest}]
        capturable = self.device.type == "cuda"  # its step count on the device: no host sync, and CUDA-graph safe
        self.optim = torch.optim.Adam(groups, lr=cfg.lr, fused=True, capturable=capturable)  # fused: one kernel for all
        self.pi_optim = torch.optim.Adam(m.pi.parameters(), lr=cfg.lr, eps=1e-5, fused=True, capturable=capturable)
        self.scale = RunningScale().to(self.device)
        lengths = torch.as_tensor(episode_lengths, dtype=torch.float32)  # episode length L in agent steps, one per task
        self.discounts = ((lengths / 5 - 1) / (lengths / 5)).clamp(0.95, 0.995).to(self.device)  # (num_tasks,)
        self.num_updates, self.latents, self.cuda_graphs = 0, None, False
        # CUDA: NaN/inf found on the device skips the optimiser step there, counted here and read at log time (no sync)
        self.defer_checks, self.skipped_steps = self.device.type == "cuda", torch.zeros((), dtype=torch.int64, device=self.device)
        self.task_ids = torch.arange(num_tasks, device=self.device)  # act()'s task index, without an upload per step
        self.prev_mean = torch.zeros(cfg.horizon, action_dim, device=self.device)
        self.set_tau()

    def compile(self) -> None:
        """torch.compile the MPPI planner and the world-model and policy losses (with backward), one graph each; optimiser
        steps and finite checks stay eager, and the eager methods are the reference. PRISM blocks switch to the fused
        Gram-Schmidt. CUDA: CUDA graphs, as TD-MPC2 does. CPU: fallback_random uses torch's random numbers (inductor's draw
        one element at a time; both forms then share the stream); realize_reads_threshold 8 recomputes a LayerNorm in Mish."""
        cpu_options = {"fallback_random": True, "realize_reads_threshold": 8}
        options = dict(mode="reduce-overhead") if self.device.type == "cuda" else dict(options=cpu_options)
        for block in self.model.moe_blocks():  # Gram-Schmidt and the mixture without the (N, K, h) basis
            block.fused = True
        for name in ("plan", "world_model_loss", "policy_loss"):  # fullgraph: a graph break is an error, not a slowdown
            setattr(self, name, torch.compile(getattr(self, name), fullgraph=True, **options))
        self.cuda_graphs = self.device.type == "cuda"

    def mark_step(self) -> None:
        """Before a compiled call on CUDA: a new step of the CUDA graphs, whose earlier outputs the caller has consumed."""
        if self.cuda_graphs:
            torch.compiler.cudagraph_mark_step_begin()

    def autocast(self):
        """The planner's and the losses' context: bf16 autocast under precision bf16 (see Precision), else a no-op."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def set_tau(self) -> None:
        """The gate temperature after num_updates updates, on the linear schedule."""
        tau = prism.tau_schedule(self.num_updates, self.cfg.tau_start, self.cfg.tau_end, self.cfg.tau_decay_updates)
        for block in self.model.moe_blocks():
            block.tau.fill_(tau)

    # ---------------------------------------------------------------- planning
    @torch.no_grad()
    def act(self, obs: np.ndarray, t0: bool, eval_mode: bool = False, task: int | None = None) -> np.ndarray:
        """Plan from one observation (t0: an episode's first step, no warm start); without MPC, pi's sample (mean in eval)."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        task_t = None if task is None else self.task_ids[task : task + 1]
        with self.autocast():
            if not self.cfg.mpc:
                action, mean, _ = self.model.policy(self.model.encode(obs, task_t), task_t)
                return (mean if eval_mode else action)[0].cpu().numpy()
            mean = torch.zeros_like(self.prev_mean)
            if not t0:
                mean[:-1] = self.prev_mean[1:]  # warm start: last step's plan, shifted by one step
            self.mark_step()
            action, mean = self.plan(obs, task_t, mean, eval_mode)
            self.prev_mean.copy_(mean)  # outside the compiled plan: a graph that mutates no input can be a CUDA graph
            return action.cpu().numpy()

    def value(self, z, actions, task):
        """Estimated return of action sequences (H, N, A) from latents z (N, L): sum gamma^t r_t + gamma^H Q(z_H, pi(z_H)),
        episodic: each term times the continuation, 0 from the first predicted terminal state on (TD-MPC2's)."""
        discount = self.discounts[0 if task is None else task]
        ret, gamma, alive = 0.0, 1.0, 1.0
        for t in range(self.cfg.horizon):
            r = two_hot_inv(self.model.reward_logits(z, actions[t], task), *self.model.bins)
            z = self.model.next(z, actions[t], task)
            ret, gamma = ret + gamma * alive * r, gamma * discount
            if self.cfg.episodic:
                alive = alive * (self.model.terminal_logit(z, task) <= 0).float()  # p(terminal) < 0.5
        action, _, _ = self.model.policy(z, task)
        return ret + gamma * alive * self.model.q(z, action, task, kind="avg")  # (N, 1)

    @torch.no_grad()
    def plan(self, obs, task, mean, eval_mode: bool):
        """MPPI (TD-MPC2's) from the initial mean (H, A): policy-prior trajectories plus Gaussian samples, refit to elites.
        Returns the action (A,) and the final mean (H, A), the next step's warm start."""
        cfg, H, A = self.cfg, self.cfg.horizon, self.action_dim
        mask = torch.ones(A, device=self.device) if task is None else self.model.action_masks[task[0]]
        z0 = self.model.encode(obs, task)  # (1, L)
        # trajectories from the policy prior, fixed over the iterations
        z = z0.expand(cfg.num_pi_trajs, -1)
        pi_actions = torch.empty(H, cfg.num_pi_trajs, A, device=self.device)
        for t in range(H):
            pi_actions[t] = self.model.policy(z, task)[0]
            if t < H - 1:
                z = self.model.next(z, pi_actions[t], task)
        z = z0.expand(cfg.num_samples, -1)
        std = torch.full((H, A), cfg.max_std, device=self.device)
        actions = torch.empty(H, cfg.num_samples, A, device=self.device)
        actions[:, : cfg.num_pi_trajs] = pi_actions
        for _ in range(self.iterations):
            noise = torch.randn(H, cfg.num_samples - cfg.num_pi_trajs, A, device=self.device)
            actions[:, cfg.num_pi_trajs :] = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1, 1) * mask
            value = self.value(z, actions, task).nan_to_num(0).squeeze(1)  # (N,)
            elite_value, elite_idx = torch.topk(value, cfg.num_elites)
            elite_actions = actions[:, elite_idx]  # (H, E, A)
            score = torch.softmax(cfg.temperature * elite_value, dim=0)  # (E,) = exp(T (v - max)) / sum
            mean = torch.einsum("e,hea->ha", score, elite_actions)
            std = torch.einsum("e,hea->ha", score, (elite_actions - mean.unsqueeze(1)) ** 2).sqrt()
            std = std.clamp(cfg.min_std, cfg.max_std) * mask
            mean = mean * mask
        choice = torch.multinomial(score, 1)  # one elite, with probability = its score (TD-MPC2's Gumbel draw)
        action = elite_actions[0].index_select(0, choice)[0]  # (A,); an index tensor, not .item(): no graph break
        if not eval_mode:
            action = action + std[0] * torch.randn(A, device=self.device)
        return action.clamp(-1, 1) * mask, mean

    # ---------------------------------------------------------------- learning
    def td_target(self, next_z, reward, task, terminal=None):
        """r + gamma (1 - terminal) min of 2 random target Qs at (z', a' ~ pi(z')), shapes (H, B, 1)."""
        action, _, _ = self.model.policy(next_z, task)
        discount = self.discounts[0] if task is None else self.discounts[task].unsqueeze(-1)
        if terminal is not None:
            discount = discount * (1 - terminal)
        return reward + discount * self.model.q(next_z, action, task, kind="min", target=True)

    def update(self, obs, action, reward, task=None, terminal=None) -> dict[str, torch.Tensor]:
        """One gradient step on (obs (H+1, B, O), action (H, B, A), reward (H, B, 1), task (B,) or None, terminal (H, B, 1)
        or None: 1 where the transition ended its episode in a terminal state, episodic only).
        Returns detached tensors, without a host sync: the losses, each MoE block's gate statistics, latent_health (which
        shows a collapse as it happens) and, with a task and a gated dynamics, (num_tasks,) per-task gate-entropy sums."""
        cfg, m = self.cfg, self.model
        tau = m.moe_blocks()[0].tau.clone() if m.moe_blocks() else torch.ones(())  # the dynamics gate's, used below
        m.train()
        self.mark_step()
        with self.autocast():  # the forward pass only; backward runs each op in its forward's dtype
            loss, out, zs = self.world_model_loss(obs, action, reward, task, terminal)
        if self.cuda_graphs:  # the policy loss's graph replays into these outputs' memory: keep copies
            out, zs = {k: v.clone() for k, v in out.items()}, zs.clone()
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_([p for g in self.optim.param_groups for p in g["params"]], cfg.grad_clip)
        checked = {text: out[k] for k, text in FINITE_CHECKS.items() if k in out} | {"world-model gradient": grad_norm}
        skipped = self.skip_if_nonfinite(self.optim, checked)
        self.optim.step()
        self.latents = zs[0].clone()  # the batch's encoded first observations, for effective_rank at log time
        pi_loss, pi_entropy, skipped = self.update_pi(zs, task, skipped)
        self.polyak_step(skipped)
        if self.defer_checks:
            self.skipped_steps += skipped  # read on the host at log time only
        m.eval()
        self.num_updates += 1
        self.set_tau()  # planning between updates, and a resumed run, see the same temperature
        q_scale = self.scale.value.clone()
        policy = {"pi_loss": pi_loss, "pi_entropy": pi_entropy, "grad_norm": grad_norm.detach(), "q_scale": q_scale}
        return out | policy | {"tau": tau}

    @torch.no_grad()
    def polyak_step(self, skipped: torch.Tensor) -> None:
        """The target Qs' Polyak step, one fused call; with deferred checks, none after a skipped update."""
        targets, online = list(self.model.target_qs.parameters()), list(self.model.qs.parameters())
        if not self.defer_checks:
            torch._foreach_lerp_(targets, online, self.cfg.polyak)
            return
        weight = self.cfg.polyak * (~skipped).float()  # a device tensor (lerp would read it on the host)
        torch._foreach_add_(targets, torch._foreach_mul(torch._foreach_sub(online, targets), weight))

    def world_model_loss(self, obs, action, reward, task=None, terminal=None):
        """TD-MPC2's world-model objective: the latent rolled along the data's actions, consistency with the encoded next
        observations, two-hot reward and value losses, rho-weighted over H. Returns (loss, metrics, latents (H+1, B, L))."""
        cfg, m, H = self.cfg, self.model, self.cfg.horizon
        with torch.no_grad():
            next_z = m.encode(obs[1:], task)  # (H, B, L), consistency targets from the online encoder
            td_target = self.td_target(next_z, reward, task, terminal)
        rho = cfg.rho ** torch.arange(H, device=self.device, dtype=torch.float32)  # (H,)
        z = m.encode(obs[0], task)
        zs, consistency, infos = [z], 0.0, []
        for t in range(H):
            z, info = m.next(z, action[t], task, diagnostics=True)
            consistency = consistency + rho[t] * F.mse_loss(z, next_z[t])
            zs.append(z)
            infos.append(info)
        zs = torch.stack(zs)  # (H+1, B, L)
        reward_logits, reward_info = m.reward_logits(zs[:-1], action, task, diagnostics=True)
        reward_loss = soft_ce(reward_logits, reward, *m.bins).mean(dim=(1, 2))  # (H,)
        q_logits = m.q(zs[:-1], action, task)  # (num_q, H, B, bins)
        value_loss = soft_ce(q_logits, td_target.unsqueeze(0).expand(m.num_q, -1, -1, -1), *m.bins).mean(dim=(0, 2, 3))
        consistency = consistency / H
        reward_loss, value_loss = (rho * reward_loss).mean(), (rho * value_loss).mean()
        loss = cfg.consistency_coef * consistency + cfg.reward_coef * reward_loss + cfg.value_coef * value_loss
        out = dict(consistency_loss=consistency.detach(), reward_loss=reward_loss.detach(), value_loss=value_loss.detach())
        if cfg.episodic:  # the termination head on the rolled-out latents (TD-MPC2's)
            logits = m.terminal_logit(zs[1:], task)
            termination_loss = F.binary_cross_entropy_with_logits(logits, terminal)
            loss = loss + cfg.termination_coef * termination_loss
            out["termination_loss"] = termination_loss.detach()
        out.update(latent_health(zs[0].detach(), next_z, consistency.detach(), rho))
        if infos[0]:
            mean = lambda key: torch.stack([i[key] for i in infos]).mean(0)  # noqa: E731  the dynamics', over the H steps
            out |= {"gate_entropy": mean("entropy"), "gate_routing": mean("routing"), "ortho_error": mean("ortho_error")}
            out["expert_load_max"] = mean("load").max()
            out |= {"reward_gate_entropy": reward_info["entropy"], "reward_gate_routing": reward_info["routing"]}
            out["reward_expert_load_max"] = reward_info["load"].max()
            if task is not None:  # per-task sums over the batch (index_add: no host sync); the caller divides
                w = torch.stack([i["w"] for i in infos])  # (H, B, K)
                entropy = prism.gate_entropy(w).mean(0)  # (B,)
                zeros = torch.zeros(m.action_masks.shape[0], device=self.device)  # (num_tasks,)
                out["task_gate_entropy_sum"] = zeros.index_add(0, task, entropy)
                out["task_samples"] = zeros.index_add(0, task, torch.ones_like(entropy))
        return loss, out, zs.detach()

    def update_pi(self, zs, task, skipped: torch.Tensor | None = None):
        """One policy-prior step on the world-model update's detached latents zs (H+1, B, L); returns (loss, mean entropy,
        whether this update's steps were skipped: see skip_if_nonfinite).
        Only the policy's parameters get gradients (an imagined rollout's cross the dynamics without reaching them)."""
        self.mark_step()
        with self.autocast():
            loss, entropy = self.policy_loss(zs, task)
        params = list(self.model.pi.parameters())
        for p, g in zip(params, torch.autograd.grad(loss, params)):
            p.grad = g
        grad_norm = nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        skipped = self.skip_if_nonfinite(self.pi_optim, {"policy loss": loss, "policy gradient": grad_norm}, skipped)
        self.pi_optim.step()
        self.pi_optim.zero_grad(set_to_none=True)
        return loss.detach(), entropy.detach(), skipped

    def policy_loss(self, zs, task):
        """-(Q/scale + entropy_coef x entropy): TD-MPC2's on zs (rho-weighted over the H+1 latents), or along an
        imagined rollout from zs[0] (--policy-update imagined / imagined-return). The Q scale is updated first."""
        cfg, m = self.cfg, self.model
        if cfg.policy_update == "tdmpc2":
            action, _, entropy = m.policy(zs, task)  # (H+1, B, A), (H+1, B, 1)
            q = m.q(zs, action, task, kind="avg", detach=True)  # (H+1, B, 1)
            self.scale.update(q[0])
            rho = cfg.rho ** torch.arange(len(q), device=self.device, dtype=torch.float32)
            loss = (-(cfg.entropy_coef * entropy + q / self.scale.value).mean(dim=(1, 2)) * rho).mean()
            return loss, entropy.mean()
        q, entropy, ret = self.imagine(zs[0].detach(), task)  # (H, B, 1) each, ret (B, 1)
        self.scale.update(q[0])
        value = q if cfg.policy_update == "imagined" else ret.unsqueeze(0)  # Algorithm 1's Q_j, or the model return
        loss = -(value / self.scale.value + cfg.entropy_coef * entropy).mean()  # -(1/H) sum_j [...], mean over the batch
        return loss, entropy.mean()

    def imagine(self, z, task):
        """Roll pi through the model for H steps from z (B, L), a_j ~ pi(z_j) reparameterised: returns Q(z_j, a_j) and the
        entropy (H, B, 1), and the PWM-style return sum_j gamma^j r_j + gamma^H Q(z_H, pi(z_H)) (B, 1); Q is detached."""
        m = self.model
        discount = self.discounts[0] if task is None else self.discounts[task].unsqueeze(-1)
        qs, entropies, ret, gamma = [], [], 0.0, 1.0
        for _ in range(self.cfg.horizon):
            action, _, entropy = m.policy(z, task)
            qs.append(m.q(z, action, task, kind="avg", detach=True))
            entropies.append(entropy)
            ret = ret + gamma * two_hot_inv(m.reward_logits(z, action, task), *m.bins)
            z, gamma = m.next(z, action, task), gamma * discount
        action, _, _ = m.policy(z, task)
        ret = ret + gamma * m.q(z, action, task, kind="avg", detach=True)
        return torch.stack(qs), torch.stack(entropies), ret

    def skip_if_nonfinite(self, optim: torch.optim.Optimizer, values: dict[str, torch.Tensor], skipped=None) -> torch.Tensor:
        """Before optim.step(): if a value is NaN/inf, nothing of the update may be applied. Eager checks (the CPU, where
        reading a flag costs nothing): drop the gradients and raise NonFiniteError now. Deferred (CUDA): no host sync; the
        fused Adam step skips itself on the device (its found_inf input, as under a GradScaler). skipped: the flag of this
        update's earlier step, whose skip skips this one too. Returns the flag (a device bool)."""
        bad = ~torch.stack([torch.isfinite(v).all() for v in values.values()]).all()
        if self.defer_checks:
            bad = bad if skipped is None else bad | skipped
            optim.found_inf = bad.float()
        elif bool(bad):
            message = self.describe_nonfinite(values)
            self.optim.zero_grad(set_to_none=True)
            self.pi_optim.zero_grad(set_to_none=True)
            raise NonFiniteError(message)
        return bad

    def describe_nonfinite(self, values: dict[str, torch.Tensor]) -> str:
        """What is NaN/inf: the values, and the world model's parts with a non-finite weight or gradient."""
        bad = [name for name, value in values.items() if not torch.isfinite(value).all()]
        modules = self.nonfinite_modules()
        where = f" (non-finite weights or gradients in: {', '.join(modules)})" if modules else ""
        return f"non-finite {', '.join(bad)} at update {self.num_updates + 1}{where}"

    def nonfinite_modules(self) -> list[str]:
        """The world model's parts (encoder, dynamics, ...) with a NaN/inf weight or gradient."""
        parts = {n: [t for p in c.parameters() for t in (p, p.grad) if t is not None] for n, c in self.model.named_children()}
        return [n for n, tensors in parts.items() if not all(torch.isfinite(t).all() for t in tensors)]

    def state_dict(self) -> dict:
        state = {"model": self.model.state_dict(), "optim": self.optim.state_dict(), "pi_optim": self.pi_optim.state_dict()}
        return state | {
            "scale": self.scale.state_dict(),
            "num_updates": self.num_updates,
            "skipped_steps": int(self.skipped_steps),
        }

    def weights(self) -> dict:
        """What analyses need (model.pt, a few MB): no optimiser state, so training cannot resume from it."""
        return {k: v for k, v in self.state_dict().items() if k not in OPTIMISER_KEYS}

    def load_state_dict(self, state: dict) -> None:
        """Load a state_dict() or weights() (then the optimisers keep their fresh state)."""
        self.model.load_state_dict(state["model"])
        if "optim" in state:
            self.optim.load_state_dict(state["optim"])
            self.pi_optim.load_state_dict(state["pi_optim"])
        self.scale.load_state_dict(state["scale"])
        self.num_updates = int(state["num_updates"])
        self.skipped_steps.fill_(state.get("skipped_steps", 0))
        self.set_tau()


class ReplayBuffer:
    """Preallocated episodes (obs (L+1, O), action (L, A), reward (L,)) in contiguous rows, row i holding obs_i and the
    action taken / reward received from it; samples sub-trajectories of horizon+1 observations within one episode.
    The rows are torch tensors: on the GPU when they fit in a quarter of its free memory (a batch is then one gather
    there, TD-MPC2's choice), else in host memory, pinned when a GPU reads them. The indices are drawn on the host.
    A terminated episode is followed by horizon - 1 absorbing transitions (its terminal observation again, action 0, reward
    0, terminal 1): a slice can start at its terminal action, so the heads meet the terminal state at every rollout step.
    capacity counts steps; the rows allow one extra observation per full-length episode, and grow as needed."""

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        max_episode_length: int,
        seed=0,
        device="cpu",
        absorbing=True,
    ):
        rows = capacity + capacity // max(max_episode_length, 1) + 1  # one extra obs row per episode
        row_bytes = 4 * (obs_dim + action_dim + 4)  # float32 obs, action, reward and terminal, and an int64 task
        cuda = torch.device(device).type == "cuda"
        on_device = cuda and rows * row_bytes < torch.cuda.mem_get_info(device)[0] / 4
        store = dict(device=device if on_device else "cpu", pin_memory=cuda and not on_device)
        self.obs, self.action = torch.zeros(rows, obs_dim, **store), torch.zeros(rows, action_dim, **store)
        self.reward, self.task = torch.zeros(rows, **store), torch.zeros(rows, dtype=torch.int64, **store)
        self.terminal = torch.zeros(rows, **store)  # 1 at the action that ended an episode in a terminal state
        self.starts = np.zeros(rows, np.int64)  # valid slice starts
        self.capacity, self.horizon, self.num_rows, self.num_starts, self.num_steps = capacity, horizon, 0, 0, 0
        self.absorbing = absorbing  # off: official TD-MPC2's layout, the terminal state at a slice's last step only
        self.num_episodes = 0
        self.rng = np.random.default_rng(seed)

    @property
    def nbytes(self) -> int:
        tensors = (self.obs, self.action, self.reward, self.task, self.terminal)
        return sum(t.numel() * t.element_size() for t in tensors) + self.starts.nbytes

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, task: int = 0, terminated: bool = False) -> None:
        """One episode (arrays or lists of steps); terminated: it ended in a terminal state (not at a time limit or an
        interruption)."""
        obs, action, reward = (np.asarray(x, np.float32) for x in (obs, action, reward))
        length, absorbing = len(action), (self.horizon - 1 if terminated and self.absorbing else 0)
        if self.num_steps + length > self.capacity:
            raise RuntimeError(f"replay buffer full ({self.num_steps} steps): raise --buffer-size")
        self.reserve(self.num_rows + length + absorbing + 1)
        r = slice(self.num_rows, self.num_rows + length + absorbing + 1)  # the last row has no action or reward
        self.obs[r] = torch.as_tensor(obs[np.minimum(np.arange(length + absorbing + 1), length)])  # absorbing: obs_L again
        self.action[r], self.reward[r], self.task[r], self.terminal[r] = 0.0, 0.0, task, 0.0
        self.action[r][:length], self.reward[r][:length] = torch.as_tensor(action), torch.as_tensor(reward)
        self.terminal[r][length - 1 : length + absorbing] = float(terminated)
        new_starts = np.arange(self.num_rows, r.stop - self.horizon)
        self.starts[self.num_starts : self.num_starts + len(new_starts)] = new_starts
        self.num_rows, self.num_starts = r.stop, self.num_starts + len(new_starts)
        self.num_steps, self.num_episodes = self.num_steps + length, self.num_episodes + 1

    def sample(self, batch_size: int, device) -> tuple[torch.Tensor, ...]:
        """Returns obs (H+1, B, O), action (H, B, A), reward (H, B, 1), task (B,), terminal (H, B, 1) on device."""
        start = self.starts[self.rng.integers(0, self.num_starts, batch_size)]
        rows = torch.from_numpy(start[None, :] + np.arange(self.horizon + 1)[:, None]).to(self.obs.device)  # (H+1, B)
        acted = rows[:-1]  # (H, B): the rows whose action, reward and terminal flag the sub-trajectory uses
        batch = (self.obs[rows], self.action[acted], self.reward[acted, None], self.task[rows[0]], self.terminal[acted, None])
        return tuple(x.to(device, non_blocking=True) for x in batch)

    def state_dict(self) -> dict:
        n = self.num_rows
        state = {k: getattr(self, k)[:n].cpu().clone() for k in ("obs", "action", "reward", "task", "terminal")}
        state["starts"] = torch.from_numpy(self.starts[: self.num_starts].copy())
        counts = [self.num_rows, self.num_starts, self.num_steps, self.num_episodes]
        return state | {"counts": counts, "rng": self.rng.bit_generator.state}

    def reserve(self, rows: int) -> None:
        """Room for `rows` rows: the tensors grow by at least a quarter when short episodes' extra rows outrun them."""
        if rows <= len(self.obs):
            return
        size = max(rows, len(self.obs) * 5 // 4)
        for key in ("obs", "action", "reward", "task", "terminal"):
            old = getattr(self, key)
            grown = torch.zeros(size, *old.shape[1:], dtype=old.dtype, device=old.device, pin_memory=old.is_pinned())
            grown[: len(old)] = old
            setattr(self, key, grown)
        self.starts = np.concatenate([self.starts, np.zeros(size - len(self.starts), np.int64)])

    def load_state_dict(self, state: dict) -> None:
        n, s, steps = state["counts"][:3]  # rows, slice starts, steps
        if steps > self.capacity:
            raise ValueError(
                f"checkpoint buffer holds {steps} steps, this run's has room for {self.capacity}: raise --buffer-size"
            )
        self.reserve(n)
        for key in ("obs", "action", "reward", "task"):
            getattr(self, key)[:n] = state[key]
        self.terminal[:n] = state["terminal"] if "terminal" in state else 0.0  # before terminations: none
        self.starts[:s] = state["starts"].numpy()
        self.num_rows, self.num_starts, self.num_steps, self.num_episodes = state["counts"]
        self.rng.bit_generator.state = state["rng"]


def evaluate(
    agent, env, episodes: int, task=None, video_path=None, record=None, push=None, log=None, on_step=None, successes=None
) -> list[float]:
    """Returns of `episodes` episodes of agent (a TDMPC2) on env (envs.py's interface) with the planner in eval mode (no
    exploration noise), of task (an int, multi-task) or None; optionally an MP4 of the first at video_path.
    record: a list that receives one dict per episode: obs (L+1, O), action (L, A), reward (L,) and contacts (L, C) (the
    contacts at obs_t). push: (first agent step, agent steps, world-frame force (3,) in N) on the root body, every episode.
    log: called with a line as each episode ends; on_step: called after every agent step (a progress bar);
    successes: a list that receives each episode's success at its last step (MyoSuite's solved; 0 elsewhere)."""
    returns, start = [], time.perf_counter()
    for i in range(episodes):
        obs, done, t, frames = env.reset(), False, 0, []
        trajectory = {"obs": [obs], "action": [], "reward": [], "contacts": []}
        while not done:
            if video_path is not None and i == 0:
                frames.append(env.render())
            if push is not None and t in (push[0], push[0] + push[1]):
                env.push(push[2] if t == push[0] else np.zeros(3))
            if record is not None:
                trajectory["contacts"].append(env.contacts())
            action = agent.act(obs, t0=t == 0, eval_mode=True, task=task)
            obs, reward, done, info = env.step(action)
            t += 1
            for key, value in zip(("obs", "action", "reward"), (obs, action, reward)):
                trajectory[key].append(value)
            if on_step is not None:
                on_step()
        returns.append(float(sum(trajectory["reward"])))
        if successes is not None:
            successes.append(info.get("success", 0.0))
        if log is not None:
            log(f"  eval episode {i + 1}/{episodes}: return {returns[-1]:7.1f} ({time.perf_counter() - start:.0f} s)")
        if record is not None:
            record.append({k: np.array(v, dtype=bool if k == "contacts" else np.float32) for k, v in trajectory.items()})
        if frames:
            import imageio  # needed only for videos

            Path(video_path).parent.mkdir(parents=True, exist_ok=True)
            imageio.mimsave(video_path, frames, fps=30, macro_block_size=1)
    return returns
