"""PPO's update on a filled SB3 rollout buffer, the arithmetic of stable-baselines3's
``PPO.train`` without its per-minibatch overhead (``ppo.update: fast``, the default).

The same algorithm, step for step: per epoch one ``np.random.permutation`` of the buffer (so
the minibatch order for a seed is SB3's), per minibatch the clipped surrogate, the value loss
(clipped when ``clip_range_vf`` is set), the entropy term, advantages normalized per minibatch
when SB3 would, gradient clipping to ``max_grad_norm``, the policy's own Adam, the KL early
stop of ``target_kl``; the same ``train/*`` logger records at the end. What it leaves out is
cost, not arithmetic:

- the buffer becomes tensors once per update, and is permuted once per epoch (SB3 indexes
  the numpy arrays and makes six tensors per minibatch);
- the forward pass calls the policy's own ``Linear`` weights with ``torch.nn.functional``
  (no module dispatch, no ``Distribution`` objects), the Gaussian's log-density and entropy in
  torch's own formulas;
- the logged means are gathered as tensors and read once (SB3 calls ``.item()`` five times per
  minibatch).

``ppo.update: sb3`` runs SB3's ``train()`` itself: the reference the tests compare this with
(losses and gradients on one batch to 1e-6, weights after a whole update).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


@dataclass
class _Net:
    """The policy's tensors, in the order its forward pass uses them."""

    pi: list[tuple[Any, Any]]  # (weight, bias) of each hidden layer of the policy MLP
    vf: list[tuple[Any, Any]]
    action: tuple[Any, Any]
    value: tuple[Any, Any]
    log_std: Any  # None for a categorical policy
    act: Any  # the hidden layers' activation (torch.tanh, torch.relu, ...)


def supported(model) -> bool:
    """Whether this path can run ``model``'s update: SB3's MlpPolicy (flattened Box
    observations, one shared flatten extractor, Linear + activation MLPs) with a diagonal
    Gaussian or a categorical action distribution. Anything else runs SB3's own update."""
    return _net(model) is not None


def _net(model) -> _Net | None:
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.distributions import (
        CategoricalDistribution,
        DiagGaussianDistribution,
    )
    from stable_baselines3.common.torch_layers import FlattenExtractor

    pol = model.policy
    acts = {torch.nn.Tanh: torch.tanh, torch.nn.ReLU: torch.relu}
    if not (isinstance(pol.features_extractor, FlattenExtractor) and pol.share_features_extractor
            and isinstance(model.observation_space, spaces.Box)
            and len(model.observation_space.shape) == 1):  # fmt: skip
        return None
    gaussian = isinstance(pol.action_dist, DiagGaussianDistribution)
    if not (gaussian or isinstance(pol.action_dist, CategoricalDistribution)):
        return None

    def layers(seq) -> tuple[list[tuple[Any, Any]], Any] | None:
        mods = list(seq)
        lin = mods[0::2]
        kinds = {type(m) for m in mods[1::2]}
        if len(mods) % 2 or not all(isinstance(m, torch.nn.Linear) for m in lin):
            return None
        if len(kinds) > 1 or (kinds and next(iter(kinds)) not in acts):
            return None
        return [(m.weight, m.bias) for m in lin], acts[next(iter(kinds))] if kinds else None

    pi, vf = layers(pol.mlp_extractor.policy_net), layers(pol.mlp_extractor.value_net)
    if pi is None or vf is None or (pi[1] and vf[1] and pi[1] is not vf[1]):
        return None
    act = pi[1] or vf[1] or torch.tanh
    return _Net(pi=pi[0], vf=vf[0], action=(pol.action_net.weight, pol.action_net.bias),
                value=(pol.value_net.weight, pol.value_net.bias),
                log_std=pol.log_std if gaussian else None, act=act)  # fmt: skip


def evaluate_actions(net: _Net, obs, actions):
    """(values, log_prob, entropy) as SB3's ``policy.evaluate_actions`` gives them."""
    import torch
    import torch.nn.functional as F

    h = obs
    for w, b in net.pi:
        h = net.act(F.linear(h, w, b))
    out = F.linear(h, *net.action)
    h = obs
    for w, b in net.vf:
        h = net.act(F.linear(h, w, b))
    values = F.linear(h, *net.value)
    if net.log_std is not None:  # torch's Normal with SB3's std = ones_like(mean) * exp(log_std)
        std = torch.ones_like(out) * net.log_std.exp()
        # two log nodes, as Normal.log_prob and Normal.entropy each take one: the gradients
        # then accumulate in SB3's order, bit for bit
        log_prob = (-((actions - out) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI).sum(dim=1)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(std)).sum(dim=1)
    else:  # torch's Categorical(logits=...)
        logp = out - out.logsumexp(dim=-1, keepdim=True)
        log_prob = logp.gather(-1, actions.long().flatten().unsqueeze(-1)).squeeze(-1)
        probs = torch.softmax(logp, dim=-1)  # Categorical.probs: softmax of its normalized logits
        entropy = -(logp.clamp(min=torch.finfo(logp.dtype).min) * probs).sum(-1)
    return values, log_prob, entropy


def _flat(arr: np.ndarray):
    """SB3's swap_and_flatten (steps x envs -> env-major rows) as a tensor."""
    import torch

    shape = arr.shape
    out = arr.swapaxes(0, 1).reshape(shape[0] * shape[1], *shape[2:])
    return torch.from_numpy(np.ascontiguousarray(out))


def minibatch_loss(model, net: _Net, batch: dict[str, Any], clip_range: float,
                   clip_range_vf: float | None) -> dict[str, Any]:  # fmt: skip
    """SB3's loss on one minibatch (tensors ``obs``, ``actions``, ``old_values``,
    ``old_log_prob``, ``advantages``, ``returns``) and the terms it logs."""
    import torch
    import torch.nn.functional as F

    values, log_prob, entropy = evaluate_actions(net, batch["obs"], batch["actions"])
    values = values.flatten()
    adv = batch["advantages"]
    if model.normalize_advantage and len(adv) > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = torch.exp(log_prob - batch["old_log_prob"])
    policy_loss = -torch.min(
        adv * ratio, adv * torch.clamp(ratio, 1 - clip_range, 1 + clip_range)
    ).mean()
    if clip_range_vf is None:
        values_pred = values
    else:
        old = batch["old_values"]
        values_pred = old + torch.clamp(values - old, -clip_range_vf, clip_range_vf)
    value_loss = F.mse_loss(batch["returns"], values_pred)
    entropy_loss = -torch.mean(entropy)
    loss = policy_loss + model.ent_coef * entropy_loss + model.vf_coef * value_loss
    with torch.no_grad():
        log_ratio = log_prob - batch["old_log_prob"]
        approx_kl = torch.mean((torch.exp(log_ratio) - 1) - log_ratio)
        clip_fraction = torch.mean((torch.abs(ratio - 1) > clip_range).float())
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss,
            "entropy_loss": entropy_loss, "approx_kl": approx_kl, "clip_fraction": clip_fraction}  # fmt: skip


def _buffer_tensors(model) -> dict[str, Any]:
    buf = model.rollout_buffer
    assert buf.full, "the rollout buffer is not filled"
    return {"obs": _flat(buf.observations), "actions": _flat(buf.actions.astype(np.float32)),
            "old_values": _flat(buf.values).flatten(), "old_log_prob": _flat(buf.log_probs).flatten(),
            "advantages": _flat(buf.advantages).flatten(), "returns": _flat(buf.returns).flatten()}  # fmt: skip


class _FlatAdam:
    """The policy's own Adam step and gradient clipping on flat copies of the parameters,
    gradients and moments (one tensor op per arithmetic step, where torch's foreach Adam on the
    CPU loops over the 16 tensors in Python and C++): the same elementwise arithmetic as
    ``clip_grad_norm_`` and ``torch.optim.Adam(foreach=True)`` (SB3's optimizer here), so the
    same weights bit for bit. The moments and the step count are written back into the
    optimizer's state at the end of the update (``finish``), so checkpoints keep its format.
    ``make`` returns None for an optimizer it does not mirror (another class or option)."""

    def __init__(self, opt, params: list[Any]):
        import torch

        self.opt, self.params = opt, params
        group = opt.param_groups[0]
        self.lr, (self.b1, self.b2), self.eps = group["lr"], group["betas"], group["eps"]
        for p in params:  # torch's _init_group for a parameter's first step
            st = opt.state[p]
            if not st:
                st["step"] = torch.tensor(0.0)
                st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        states = [opt.state[p] for p in params]
        self.steps = float(states[0]["step"])
        self.m = torch.cat([s["exp_avg"].reshape(-1) for s in states])
        self.v = torch.cat([s["exp_avg_sq"].reshape(-1) for s in states])
        self.p = torch.cat([p.detach().reshape(-1) for p in params])
        self.sizes = [p.numel() for p in params]

    @classmethod
    def make(cls, opt, params: list[Any]) -> _FlatAdam | None:
        import torch

        if type(opt) is not torch.optim.Adam or len(opt.param_groups) != 1:
            return None
        g = opt.param_groups[0]
        if (g["amsgrad"] or g["weight_decay"] or g["maximize"] or g["capturable"]
                or g["differentiable"] or g.get("fused") or not g.get("foreach")
                or isinstance(g["lr"], torch.Tensor) or g.get("decoupled_weight_decay")):  # fmt: skip
            return None
        steps = {float(opt.state[p]["step"]) for p in params if opt.state[p]}
        if len(steps) > 1 or (steps and len(opt.state) != len(params)):
            return None
        return cls(opt, params)

    def step(self, max_grad_norm: float) -> None:
        """clip_grad_norm_(params, max_grad_norm), then Adam's step."""
        import torch

        grads = [p.grad for p in self.params]
        # clip_grad_norm_: the norm of the per-tensor norms, then every gradient scaled
        norms = torch._foreach_norm(grads, 2.0)
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        coef = torch.clamp(max_grad_norm / (total + 1e-6), max=1.0)
        g = torch.cat([x.reshape(-1) for x in grads])
        g.mul_(coef)
        # Adam (torch's _multi_tensor_adam, no amsgrad, weight decay or capturable)
        self.steps += 1.0
        self.m.lerp_(g, 1 - self.b1)
        self.v.mul_(self.b2)
        self.v.addcmul_(g, g, value=1 - self.b2)
        bc1, bc2 = 1 - self.b1**self.steps, 1 - self.b2**self.steps
        denom = self.v.sqrt()
        denom.div_(bc2**0.5)
        denom.add_(self.eps)
        self.p.addcdiv_(self.m, denom, value=(self.lr / bc1) * -1)
        with torch.no_grad():
            torch._foreach_copy_([p.view(-1) for p in self.params], self.p.split(self.sizes))
        for p in self.params:
            p.grad = None  # zero_grad(set_to_none=True)

    def finish(self) -> None:
        """The moments and the step count back into the optimizer's state tensors."""
        import torch

        states = [self.opt.state[p] for p in self.params]
        torch._foreach_copy_([s["exp_avg"].view(-1) for s in states], self.m.split(self.sizes))
        torch._foreach_copy_([s["exp_avg_sq"].view(-1) for s in states],
                             self.v.split(self.sizes))  # fmt: skip
        for s in states:
            s["step"].fill_(self.steps)


def train(model) -> None:
    """``model.train()`` (SB3's PPO update) on the same buffer, the same minibatches and the same
    arithmetic, faster (the module's docstring says where the time went)."""
    import torch
    from stable_baselines3.common.utils import explained_variance

    net = _net(model)
    if net is None:
        model.train()
        return
    pol = model.policy
    pol.set_training_mode(True)
    model._update_learning_rate(pol.optimizer)
    clip_range = model.clip_range(model._current_progress_remaining)
    clip_range_vf = (model.clip_range_vf(model._current_progress_remaining)
                     if model.clip_range_vf is not None else None)  # fmt: skip
    data = _buffer_tensors(model)
    n, bs = len(data["advantages"]), model.batch_size
    params = list(pol.parameters())
    logs: dict[str, list[Any]] = {k: [] for k in ("policy_loss", "value_loss", "entropy_loss",
                                                  "clip_fraction")}  # fmt: skip
    kls: list[Any] = []
    terms: dict[str, Any] = {}
    go_on = True
    flat = _FlatAdam.make(pol.optimizer, params)
    for p in params:
        p.grad = None
    for _epoch in range(model.n_epochs):
        kls = []
        perm = torch.from_numpy(np.random.permutation(n))  # SB3's draw, from numpy's RNG
        epoch = {k: v.index_select(0, perm) for k, v in data.items()}
        for start in range(0, n, bs):
            batch = {k: v[start : start + bs] for k, v in epoch.items()}
            terms = minibatch_loss(model, net, batch, clip_range, clip_range_vf)
            for k in logs:
                logs[k].append(terms[k].detach())
            kls.append(terms["approx_kl"])
            if model.target_kl is not None and terms["approx_kl"].item() > 1.5 * model.target_kl:
                go_on = False
                break
            if flat is None:
                pol.optimizer.zero_grad()
                terms["loss"].backward()
                torch.nn.utils.clip_grad_norm_(params, model.max_grad_norm)
                pol.optimizer.step()
            else:
                terms["loss"].backward()
                flat.step(model.max_grad_norm)
        model._n_updates += 1
        if not go_on:
            break
    if flat is not None:
        flat.finish()
    _record(model, logs, kls, terms, clip_range, clip_range_vf, explained_variance)


def _record(model, logs, kls, terms, clip_range, clip_range_vf, explained_variance) -> None:
    """SB3's ``train/*`` records: means over the update's minibatches (approx_kl: the last
    epoch's), the last loss."""
    import torch

    def mean(xs: list[Any]) -> float:
        return float(np.mean(torch.stack(xs).double().numpy())) if xs else float("nan")

    buf = model.rollout_buffer
    rec = model.logger.record
    rec("train/entropy_loss", mean(logs["entropy_loss"]))
    rec("train/policy_gradient_loss", mean(logs["policy_loss"]))
    rec("train/value_loss", mean(logs["value_loss"]))
    rec("train/approx_kl", mean(kls))
    rec("train/clip_fraction", mean(logs["clip_fraction"]))
    rec("train/loss", terms["loss"].item())
    rec("train/explained_variance", explained_variance(buf.values.flatten(), buf.returns.flatten()))
    if hasattr(model.policy, "log_std"):
        rec("train/std", torch.exp(model.policy.log_std).mean().item())
    rec("train/n_updates", model._n_updates, exclude="tensorboard")
    rec("train/clip_range", clip_range)
    if clip_range_vf is not None:
        rec("train/clip_range_vf", clip_range_vf)
