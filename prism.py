"""PRISM: the gated orthogonal mixture of experts of the Prismatic World Model.

After "Prismatic World Model: Learning Compositional Dynamics for Planning in Hybrid Systems" by Mingwei Li, Xiaoyuan
Zhang, Chengwei Yang, Zilong Zheng and Yaodong Yang (its §III-B and Algorithm 1). MIT licence: copy this file into your
own agent; it needs only torch. For a batch of inputs x = [z, a] (or [z, a, e_task]) and gate context c = x:

    u_k = E_k(x)                                   K expert MLPs, run as one batched matmul per layer
    v~_k = u_k - sum_{i<k} <v_i, u_k> v_i          Eq. 5: stabilised classical Gram-Schmidt over the K axis
    v_k = v~_k / (||v~_k||_2 + eps)
    w = softmax(G(c) / tau_t)                      gate, temperature tau_t on a schedule (a saved buffer)
    m = sum_k w_k v_k                              the mixture, in R^h, ||m|| <= 1
    y = W LayerNorm(m) + b                         shared output head on the mixture rescaled to norm ~sqrt(h)

The LayerNorm gives the head an input of a TD-MPC2 hidden layer's scale (||m|| <= 1 against ~sqrt(h)); without it
(`mixture="unit"`) the head learns ~sqrt(h) times slower under Adam and the gate goes one-hot to make its output larger.
`Dynamics` wraps a head into TD-MPC2's latent transition, by default z' = SimNorm(LayerNorm(y)) as TD-MPC2 ends; the
paper's residual form z_{t+1} = z_t + sum_k w_k v_k is an option, because one that is an identity at initialisation
lets the consistency loss be met by an encoder that stops moving. Three families share one interface: `prism`
(orthogonal MoE), `moe` (the same without Gram-Schmidt) and `mlp` (TD-MPC2's monolithic net).

    python -c "import torch, prism; print(prism.PrismBlock(10, 3, num_experts=4, expert_dim=16)(torch.randn(5, 10)).shape)"
"""

from typing import Literal, get_args

import torch
import torch.nn as nn
import torch.nn.functional as F

# what an agent that copies this file uses
__all__ = ["PrismBlock", "Dynamics", "make_head", "gram_schmidt", "gate_entropy"]

Family = Literal["prism", "moe", "mlp"]  # orthogonal MoE, the same without Gram-Schmidt, TD-MPC2's monolithic net
FAMILIES = get_args(Family)
Residual = Literal["none", "log", "linear"]
Mixture = Literal["layernorm", "unit"]
RESIDUALS, MIXTURES = get_args(Residual), get_args(Mixture)


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish, x * tanh(softplus(x)), in the closed form x * n / (n + 2) with n = e^x (e^x + 2): the same function to float32
    rounding, and faster than torch's kernel on the CPU, where Mish is a large share of a plan. On a GPU, torch's own
    kernel (one launch instead of five)."""
    if x.is_cuda:
        return F.mish(x)
    e = torch.exp(x.clamp(max=20.0))  # beyond 20, n / (n + 2) == 1 in float32
    n = e * (e + 2)
    return x * n / (n + 2)


class Mish(nn.Module):
    def forward(self, x):
        return mish(x)


class SimNorm(nn.Module):
    """Simplicial normalisation (TD-MPC2): a softmax over consecutive groups of `simplex_dim` features, in float32."""

    def __init__(self, simplex_dim: int = 8):
        super().__init__()
        self.simplex_dim = simplex_dim

    def forward(self, x):
        shape = x.shape
        x = x.view(*shape[:-1], shape[-1] // self.simplex_dim, self.simplex_dim)  # (..., groups, simplex_dim)
        return F.softmax(x.float(), dim=-1).view(shape)


class LayerNorm(nn.LayerNorm):
    """nn.LayerNorm computed in float32 whatever the input dtype: under bf16 autocast its statistics stay float32."""

    def forward(self, x):
        return F.layer_norm(x.float(), self.normalized_shape, self.weight, self.bias, self.eps)


class NormedLinear(nn.Sequential):
    """Linear -> (Dropout) -> LayerNorm -> activation (Mish unless given), TD-MPC2's hidden layer."""

    def __init__(self, in_dim: int, out_dim: int, act: nn.Module | None = None, dropout: float = 0.0):
        layers = [nn.Linear(in_dim, out_dim)] + ([nn.Dropout(dropout)] if dropout else [])
        super().__init__(*layers, LayerNorm(out_dim), act if act is not None else Mish())


def mlp(in_dim: int, hidden_dims: list[int], out_dim: int, act: nn.Module | None = None, dropout: float = 0.0) -> nn.Sequential:
    """TD-MPC2's MLP: NormedLinear hidden layers (dropout on the first only), then a Linear, or a NormedLinear with `act`."""
    dims = [in_dim] + hidden_dims
    layers = [NormedLinear(dims[i], dims[i + 1], dropout=dropout * (i == 0)) for i in range(len(dims) - 1)]
    layers.append(NormedLinear(dims[-1], out_dim, act=act) if act is not None else nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


class StackedLinear(nn.Module):
    """K independent Linear layers (optionally -> LayerNorm -> Mish) held as one (K, in, out) weight: the experts, the Qs.

    forward(x) maps x (N, in), shared by all K, or (K, N, in) to (K, N, out) with one batched matmul. `idx` selects a
    subset of the members, `detach` uses the weights without gradient (TD-MPC2's policy loss reads the Qs this way)."""

    def __init__(self, num: int, in_dim: int, out_dim: int, normed: bool = True, dropout: float = 0.0):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(num, 1, out_dim))
        nn.init.trunc_normal_(self.weight, std=0.02)
        self.normed, self.dropout = normed, dropout
        if normed:  # one LayerNorm affine per member
            self.ln_weight = nn.Parameter(torch.ones(num, 1, out_dim))
            self.ln_bias = nn.Parameter(torch.zeros(num, 1, out_dim))

    def forward(self, x, idx: torch.Tensor | None = None, detach: bool = False):
        params = [self.weight, self.bias] + ([self.ln_weight, self.ln_bias] if self.normed else [])
        if idx is not None:
            params = [p[idx] for p in params]
        if detach:
            params = [p.detach() for p in params]
        weight, bias = params[0], params[1]
        if x.dim() == 2:
            x = x.expand(weight.shape[0], *x.shape)  # (K, N, in), a view
        y = torch.baddbmm(bias, x, weight)  # (K, N, out)
        if self.dropout and self.training:
            y = F.dropout(y, self.dropout)
        if self.normed:
            y = mish(F.layer_norm(y.float(), y.shape[-1:]) * params[2] + params[3])  # float32 statistics
        return y


def gram_schmidt(u: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Eq. 5: stabilised classical Gram-Schmidt of u (..., K, h) over the K axis; returns v (..., K, h).

    v~_k = u_k - sum_{i<k} <v_i, u_k> v_i,  v_k = v~_k / (||v~_k||_2 + eps). Differentiable, and finite for zero
    or collinear inputs: ||v_k|| = ||v~_k|| / (||v~_k|| + eps) <= 1, so a degenerate expert gives a short vector (zero for
    u_k = 0) instead of a division by zero. Loops over K only."""
    vs = []
    for k in range(u.shape[-2]):
        v_tilde = u_k = u[..., k, :]  # (..., h)
        for v_i in vs:  # elementwise products: faster than batched tiny matmuls over the samples
            v_tilde = v_tilde - (v_i * u_k).sum(-1, keepdim=True) * v_i
        vs.append(v_tilde / (torch.linalg.vector_norm(v_tilde, dim=-1, keepdim=True) + eps))
    return torch.stack(vs, dim=-2)


def gram_schmidt_coefficients(u: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 5 in coefficient space: the lower-triangular C (..., K, K) with v = C u, and the Gram matrix G = u u^T. The
    same recursion as gram_schmidt, on K x K numbers instead of h-vectors: writing v_i = sum_j C_ij u_j,
    <v_i, u_k> = (C G)_ik and ||v~_k||^2 = r_k G r_k^T for the coefficients r_k of v~_k. A mixture sum_k w_k v_k =
    (w^T C) u then needs no (..., K, h) tensor v at all: the form the compiled block uses (PrismBlock.fused). It agrees
    with gram_schmidt to float32 rounding; both lose digits as experts become collinear, this one (squared norms) more."""
    gram = u @ u.transpose(-1, -2)  # (..., K, K), <u_j, u_k>
    eye = torch.eye(u.shape[-2], dtype=u.dtype, device=u.device)
    rows = []  # C_i (..., K) for i < k
    for k in range(u.shape[-2]):
        r = eye[k].expand(gram.shape[:-1])  # v~_k = u_k - sum_{i<k} <v_i, u_k> v_i, in coefficients
        for c_i in rows:
            r = r - (c_i * gram[..., k]).sum(-1, keepdim=True) * c_i
        norm_sq = ((r.unsqueeze(-2) @ gram).squeeze(-2) * r).sum(-1, keepdim=True)  # ||v~_k||^2 = r_k G r_k^T
        norm = norm_sq.clamp_min(1e-20).sqrt()  # the floor: >= 0 after rounding, and a finite gradient at u_k = 0
        rows.append(r / (norm + eps))
    return torch.stack(rows, dim=-2), gram


class Gate(nn.Module):
    """The gate network G(c) -> (N, K) logits, which the paper leaves unspecified: a Linear on the raw c, init std 0.02
    (TD-MPC2's), so that the gate starts near uniform and sharpens only as the world-model loss asks."""

    def __init__(self, in_dim: int, num_experts: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_experts, in_dim))  # not an nn.Linear: init_weights leaves it alone
        self.bias = nn.Parameter(torch.zeros(num_experts))
        nn.init.trunc_normal_(self.weight, std=0.02)

    def forward(self, c: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """w = softmax(G(c) / tau), (N, K) in float32."""
        return F.softmax(F.linear(c, self.weight, self.bias).float() / tau, dim=-1)


class PrismBlock(nn.Module):
    """The PRISM block: K experts, Gram-Schmidt (Eq. 5), a softmax gate with temperature, a shared head. With
    orthogonal=False it is the `moe` family, the paper's vanilla-MoE ablation: the same block without Gram-Schmidt.

    forward(x, diagnostics=True) also returns moe_diagnostics' detached statistics. The learner sets `tau`; `fused`
    computes the mixture as (w^T C) u with gram_schmidt_coefficients (the compiled form); Eq. 5 as written is the
    reference."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        num_experts: int,
        expert_dim: int,
        orthogonal: bool = True,
        eps: float = 1e-6,
        mixture: str = "layernorm",
    ):
        super().__init__()
        if mixture not in MIXTURES:
            raise ValueError(f"unknown mixture {mixture!r}; choose one of {', '.join(MIXTURES)}")
        if not 1 <= num_experts <= expert_dim:
            raise ValueError(
                f"num_experts={num_experts} must be in [1, expert_dim={expert_dim}]: K orthonormal vectors need K <= h"
            )
        self.num_experts, self.orthogonal, self.eps = num_experts, orthogonal, eps
        self.expert1 = StackedLinear(num_experts, in_dim, expert_dim)  # Linear -> LayerNorm -> Mish, per expert
        self.expert2 = StackedLinear(num_experts, expert_dim, expert_dim)
        self.gate = Gate(in_dim, num_experts)
        # LayerNorm(m): the head's input gets norm ~sqrt(h) whatever the gate does ("unit": the raw mixture, ||m|| <= 1)
        self.mixture_norm = LayerNorm(expert_dim) if mixture == "layernorm" else nn.Identity()
        self.head = nn.Linear(expert_dim, out_dim)
        self.register_buffer("tau", torch.ones(()))
        self.fused = False

    def forward(self, x: torch.Tensor, diagnostics: bool = False):
        """y (..., out) of inputs x (..., in), which the experts and the gate both read."""
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])  # (N, in)
        u = self.expert2(self.expert1(x)).transpose(0, 1)  # (N, K, h)
        w = self.gate(x, self.tau)  # (N, K)
        fused = self.fused and self.orthogonal  # the moe family has no Gram-Schmidt to fuse
        if fused:  # its products are matmuls, which bf16 autocast would run in bfloat16: Eq. 5 stays float32
            with torch.autocast(x.device.type, enabled=False):
                coef, gram_u = gram_schmidt_coefficients(u, self.eps)  # v = C u
                m = ((w.unsqueeze(-2) @ coef) @ u).squeeze(-2)  # (N, h), sum_k w_k v_k = (w^T C) u
        else:
            v = gram_schmidt(u, self.eps) if self.orthogonal else u  # (N, K, h)
            m = (w.unsqueeze(-1) * v).sum(-2)  # (N, h), sum_k w_k v_k
        y = self.head(self.mixture_norm(m)).view(*lead, -1)
        if not diagnostics:
            return y
        with torch.no_grad(), torch.autocast(x.device.type, enabled=False):  # V V^T (N, K, K) in float32
            gram = coef @ gram_u @ coef.transpose(-1, -2) if fused else v @ v.transpose(-1, -2)
        return y, moe_diagnostics(w, gram)


def gate_entropy(w: torch.Tensor) -> torch.Tensor:
    """H(w) in nats over the last axis (K experts): log K for a uniform gate, 0 for a one-hot one."""
    return -(w * torch.log(w + 1e-12)).sum(-1)


def routing_information(w: torch.Tensor) -> torch.Tensor:
    """H(mean_N w) - mean_N H(w) of gate weights w (N, K), I(sample; expert) under the gate: 0 for a gate giving every
    sample the same weights, however sharp; log K for a one-hot gate using every expert equally."""
    return gate_entropy(w.mean(0)) - gate_entropy(w).mean()


@torch.no_grad()
def moe_diagnostics(w: torch.Tensor, gram: torch.Tensor) -> dict[str, torch.Tensor]:
    """Gate weights w (N, K), mean gate entropy H(w) in nats, routing information H(mean w) - mean H(w), mean
    ||V V^T - I||_F from the basis' Gram matrix V V^T (N, K, K), per-expert load (mean w, (K,)). w is detached: no_grad
    does not detach an input, and an undetached w would keep the update's graph alive."""
    ortho_error = torch.linalg.matrix_norm(gram - torch.eye(gram.shape[-1], device=gram.device)).mean()
    entropy, routing = gate_entropy(w).mean(), routing_information(w)
    return {"w": w.detach(), "entropy": entropy, "routing": routing, "ortho_error": ortho_error, "load": w.mean(0)}


def make_head(family: str, in_dim: int, out_dim: int, mlp_dim: int, num_experts: int, expert_dim: int, **block) -> nn.Module:
    """The dynamics or reward net of a family (mlp: TD-MPC2's 2-hidden-layer MLP); `block`: the PrismBlock's options."""
    if family == "mlp":
        return mlp(in_dim, [mlp_dim, mlp_dim], out_dim)
    if family in ("prism", "moe"):
        return PrismBlock(in_dim, out_dim, num_experts, expert_dim, orthogonal=family == "prism", **block)
    raise ValueError(f"unknown dynamics family {family!r}; choose one of {', '.join(FAMILIES)}")


class Dynamics(nn.Module):
    """Latent transition z' = f(z, x). MoE families, by `residual`: 'none' SimNorm(LayerNorm(head(x))), the default:
    TD-MPC2's ending, and the authors' structure; 'log' SimNorm(log z + head(x)) (a zero update returns z exactly, so
    an encoder that stops moving meets the consistency loss); 'linear' SimNorm(z + head(x)), the paper's residual as
    printed (z_{t+1} = z_t + y). mlp: SimNorm(LayerNorm(head(x))), TD-MPC2's own. x = [z, a] (or [z, a, e_task])."""

    def __init__(self, head: nn.Module, simplex_dim: int = 8, residual: str = "none"):
        super().__init__()
        if residual not in RESIDUALS:
            raise ValueError(f"unknown residual {residual!r}; choose one of {', '.join(RESIDUALS)}")
        self.head, self.simnorm = head, SimNorm(simplex_dim)
        self.moe = isinstance(head, PrismBlock)
        self.residual = residual if self.moe else "none"
        self.out_norm = nn.Identity()  # TD-MPC2 ends its dynamics with LayerNorm before SimNorm
        if not self.moe:
            last = self.head[-1]
            self.head[-1] = NormedLinear(last.in_features, last.out_features, act=nn.Identity())
        elif residual == "none":
            self.out_norm = LayerNorm(head.head.out_features)

    def forward(self, z: torch.Tensor, x: torch.Tensor, diagnostics: bool = False):
        """z' (..., L); with diagnostics also the block's info ({} for the mlp)."""
        y, info = self.head(x, diagnostics=True) if diagnostics and self.moe else (self.head(x), {})
        z_next = self.end(z, y)
        return (z_next, info) if diagnostics else z_next

    def end(self, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The transition's ending: SimNorm of the head's output y, normalised or added to z by `residual`."""
        y = self.out_norm(y)
        if self.residual == "log":
            y = y + torch.log(z.clamp_min(1e-6))
        elif self.residual == "linear":
            y = y + z
        return self.simnorm(y)


def tau_schedule(update: int, tau_start: float, tau_end: float, decay_updates: int) -> float:
    """Gate temperature after `update` gradient steps: linear from tau_start to tau_end over decay_updates, then flat."""
    frac = min(max(update, 0) / max(decay_updates, 1), 1.0)
    return tau_start + frac * (tau_end - tau_start)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def init_weights(module: nn.Module) -> None:
    """TD-MPC2's init: trunc-normal(std 0.02) Linear weights, zero biases (StackedLinear inits itself the same way)."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def zero_last_layer(module: nn.Module) -> None:
    """Zero the output layer (TD-MPC2 does this for reward and Q, so both start at a prediction of 0)."""
    last = module.head if isinstance(module, PrismBlock) else module[-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
