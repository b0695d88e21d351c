"""The dynamics ensemble every model-based agent shares (MOPO's recipe).

Seven Gaussian members, four hidden layers of 200 Swish units, all one batched
layer; trained by Gaussian negative log-likelihood on ``(s, a) -> (s' - s[, r])``
with standardised inputs, log-variance soft-clamped between learnable bounds,
weight decay rising by layer, a holdout split, early stopping when no member
improves by 1% for 5 epochs, and the 5 members with the lowest holdout error
kept as elites (``holdout_score`` says which error). A trained ensemble is
cached by (data, seed, config).

``precision="bfloat16"`` runs the square hidden-to-hidden layers under
bfloat16 autocast (AMX or tensor cores do those products several times
faster), while the input layer, the head and the loss stay in float32.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal, get_args

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from baselines.termination import termination_fn
from offirl_bench.config import AT_LEAST_ONE, FRACTION, POSITIVE
from offirl_bench.data import Transitions
from offirl_bench.nn import EnsembleLinear, autocast, descend, fused_adam, init_parameters
from offirl_bench.results import save_torch_atomically

WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
Precision = Literal["float32", "bfloat16"]
PRECISIONS = get_args(Precision)
HoldoutScore = Literal["mean", "state_and_reward"]
HOLDOUT_SCORES = get_args(HoldoutScore)
BoundsWeight = Literal["constant", "nll_beta"]
BOUNDS_WEIGHTS = get_args(BoundsWeight)
BOUNDS_COEFFICIENT = 0.01
"""The weight of the log-variance bound term ``max_logvar - min_logvar`` per output (MBPO's)."""
CACHE_VERSION = 2
"""Part of every cache key; raised when the same key would train a different ensemble (2: weights drawn from the
ensemble's own generator instead of the global RNG)."""


@dataclass
class DynamicsConfig:
    """Hyper-parameters of the dynamics ensemble and its training."""

    members: int = 7
    """Ensemble members."""
    elites: int = 5
    """Members kept as elites (the lowest holdout error)."""
    hidden: int = 200
    """Units per hidden layer of each member."""
    layers: int = 4
    """Hidden layers of each member."""
    lr: float = 1e-3
    """Learning rate of the ensemble."""
    batch_size: int = 256
    """Transitions per member per update."""
    holdout: int = 1000
    """Transitions held out to pick the elites and to stop early."""
    updates_per_epoch: int = 1000
    """Ensemble updates between holdout evaluations."""
    max_epochs: int = 100
    """Upper bound on epochs. On Hopper's datasets it binds: no ensemble has stopped early. On hopper-medium
    (seeds 1 and 2, ``leaderboard/diagnostics/dynamics-epochs/``) the best member's holdout MSE was 0.0144 / 0.0115
    after 20 epochs, 0.0069 / 0.0043 after 40, 0.0027 / 0.0026 after 80 and 0.0023 / 0.0020 after 100 (52 minutes,
    one thread beside another run)."""
    patience: int = 5
    """Epochs without a 1% holdout improvement before stopping."""
    precision: Precision = "float32"
    """``float32``, or ``bfloat16`` for the hidden-to-hidden layers (faster on CPUs with AMX and on GPUs)."""
    holdout_score: HoldoutScore = "mean"
    """The holdout error that the early stop and the choice of elites read: ``mean``, each member's mean squared
    error over all its outputs (MOPO's); or ``state_and_reward``, the state outputs' mean plus the reward's own, so
    that a reward head weighs as much as the whole state (the same as ``mean`` without a reward head). Why it exists:
    on ant-mixed (COMBO seed 0), the 14 joint-velocity deltas make 96% of the mean's sum and their error stays at
    0.90-0.94 of their variance, so the mean fell 1.7% from the early stop at 9 epochs to 30 epochs, while the
    reward's own error fell 58% (1.66 to 0.70, against a variance of 2.17) and its correlation with the true reward
    on ``D`` rose from 0.51 to 0.88 (``leaderboard/diagnostics/README.md``, ``ant-mixed``)."""

    nll_beta: float = 0.0
    """The beta of beta-NLL (Seitzer et al., 2022): each output's Gaussian NLL term is weighted by its predicted
    variance to the power beta (held constant in the gradient), so that outputs the ensemble calls noisy still
    pull their means; 0: the plain NLL (MOPO's), 1: the means get mean-squared-error gradients. Why it exists:
    on ant-mixed the plain NLL gives the near-constant contact-force outputs log-variances of -7 to -10 and 64-70%
    of the variance-weighted error, and the velocity changes (log-variance 0.9-1.4) are not fitted at all
    (error 0.98 of their variance; ``baselines.experiments.dynamics_outputs``). With 0.5 the same ensemble's
    holdout MSE fell from 1.271 to 0.046 and its velocity error to 0.014 of their variance (1.0: 0.051, 0.012).
    COMBO on it (ant-mixed, seed 0, standard budget; ``leaderboard/diagnostics/README.md``, ``dynamics-nll-beta/``)
    ended at 33.1 (last five points 24.6, no collapse) where the plain-NLL record ended at -51.0 and BC scores
    30.1, so the model-based agents' ``standard`` budget sets 0.5 on Ant (``ComboConfig``; COMBO's seeds 1 and 2
    then ended at 17.8 and 32.4, and CAMERON, seed 0, at 27.8 against 4.5 with the plain NLL); the default stays
    MOPO's everywhere else. Its predicted variances are not calibrated under
    the default bound term: see ``bounds_weight``."""

    bounds_weight: BoundsWeight = "constant"
    """How the log-variance bound term weighs against the NLL. ``constant``: 0.01 per output whatever
    ``nll_beta`` (MBPO's; the only form at ``nll_beta=0``, where both forms are the same); ``nll_beta``: each
    output's term is weighted by the mean of its beta-NLL weight ``exp(nll_beta * logvar)`` (held constant), so
    the bounds pull against the NLL as hard as at ``nll_beta=0``. Why it exists: beta-NLL scales the NLL's pull on
    a log-variance by ``var^beta`` and leaves the bound term's 0.01 as it is, so on an output the ensemble fits
    well the floor ``min_logvar`` settles where ``members / outputs * var^beta = 0.01``, whatever the output's
    error: ``var = (0.01 * 106 / 7)^2 = 0.023`` at beta 0.5 on ant-mixed with a reward head (log-variance -3.78).
    The 0.5 ensemble of COMBO seed 0 has ``min_logvar`` -3.69 on its positions (-3.73 on the torso height) and its
    ``max_logvar`` has fallen below it (-19), so every predicted variance is its floor: the torso height's
    predicted noise has std 0.155 where the data's one-step change has std 0.033, and 16.7% of the sampled model
    steps from ``D``'s rows end the episode (0.3% in the data, 0.3% at the mean prediction;
    ``baselines.experiments.dynamics_outputs``). That is why COMBO's rollouts in that model end after 7 steps.
    With ``nll_beta`` weighting, the floor's balance is ``1 - error^2 / var = 0.01 * outputs / members``, as at
    beta 0 (``tests/test_dynamics.py``). Trained on ant-mixed (seed 0, beta 0.5): a sampled step ends the
    episode in 0.42% of ``D``'s rows (data 0.32%), the torso height's noise std is 0.020, and the velocities and
    the reward are fitted as well as under ``constant``, but the contact forces are left unfitted again (error
    0.99 of their variance against 0.58). COMBO on it (ant-mixed, seed 0; ``leaderboard/diagnostics/README.md``,
    ``dynamics-nll-beta/``): rollouts of 36-58 steps where the constant term's end after 7, but final 29.0, last
    five 22.8 and curve mean 14.8, against 33.1, 24.6 and 21.6 on the constant term; so the default stays."""

    ADDED_DEFAULTS: ClassVar[dict] = {
        "precision": "float32",
        "holdout_score": "mean",
        "nll_beta": 0.0,
        "bounds_weight": "constant",
    }
    """Fields added after ensembles were cached, whose defaults are the code before them: left out of the cache
    key at these values, so those ensembles keep their keys, and filled in for run records made before them."""
    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(
            ("members", "elites", "hidden", "layers", "batch_size", "holdout", "updates_per_epoch", "max_epochs"),
            AT_LEAST_ONE,
        ),
        "patience": AT_LEAST_ONE,
        "lr": POSITIVE,
        "nll_beta": FRACTION,
    }

    def __post_init__(self):
        choices = {"precision": PRECISIONS, "holdout_score": HOLDOUT_SCORES, "bounds_weight": BOUNDS_WEIGHTS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"dynamics {name} must be one of {', '.join(allowed)}, not {getattr(self, name)!r}")

    def cache_identity(self) -> dict:
        """The fields that name the ensemble this config trains: all but the added ones at their old defaults,
        with ``bounds_weight`` read as ``constant`` at ``nll_beta=0``, where both weights are the same term."""
        fields = dataclasses.asdict(self)
        if self.nll_beta == 0:
            fields["bounds_weight"] = "constant"
        added = self.ADDED_DEFAULTS
        return {name: value for name, value in fields.items() if name not in added or added[name] != value}


class DynamicsEnsemble(nn.Module):
    """Gaussian MLP ensemble predicting ``(s' - s, r)`` (or ``s' - s`` alone) from ``(s, a)``."""

    def __init__(self, obs_dim: int, act_dim: int, config: DynamicsConfig, with_reward: bool):
        super().__init__()
        self.obs_dim, self.act_dim, self.with_reward, self.config = obs_dim, act_dim, with_reward, config
        self.out_dim = obs_dim + int(with_reward)
        sizes = [obs_dim + act_dim] + [config.hidden] * config.layers
        self.hidden = nn.ModuleList(EnsembleLinear(config.members, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.head = EnsembleLinear(config.members, sizes[-1], 2 * self.out_dim)
        self.max_logvar = nn.Parameter(torch.full((1, 1, self.out_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((1, 1, self.out_dim), -10.0))
        self.register_buffer("input_mean", torch.zeros(obs_dim + act_dim))
        self.register_buffer("input_std", torch.ones(obs_dim + act_dim))
        self.register_buffer("elite_index", torch.arange(config.elites))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and soft-clamped log-variance, ``(members, batch, out_dim)``; inputs ``(batch, .)`` or
        ``(members, batch, .)``."""
        x = (torch.cat([obs, action], -1) - self.input_mean) / self.input_std
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.config.members, -1, -1)
        x = F.silu(self.hidden[0](x))
        with autocast(x.device, self.config.precision):
            for layer in self.hidden[1:]:
                x = F.silu(layer(x))
        mean, logvar = self.head(x.float()).chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def loss(self, obs, action, target) -> torch.Tensor:
        """Gaussian (beta-)NLL summed over members, plus the log-variance bound term and layer-wise weight decay."""
        mean, logvar = self(obs, action)
        nll = gaussian_nll(mean, logvar, target, self.config.nll_beta)
        decay = sum(wd * layer.weight.pow(2).sum() / 2 for wd, layer in zip(WEIGHT_DECAYS, [*self.hidden, self.head]))
        return nll + self.bounds_penalty(logvar) + decay

    def bounds_penalty(self, logvar: torch.Tensor) -> torch.Tensor:
        """The term that pulls ``max_logvar`` down and ``min_logvar`` up, weighted as ``config.bounds_weight``
        says; ``logvar``: the batch's predicted log-variances, ``(members, batch, out_dim)``."""
        beta = self.config.nll_beta
        if self.config.bounds_weight == "constant" or beta == 0:
            return BOUNDS_COEFFICIENT * (self.max_logvar.sum() - self.min_logvar.sum())
        weight = torch.exp(beta * logvar.detach()).mean((0, 1), keepdim=True)
        return BOUNDS_COEFFICIENT * ((self.max_logvar - self.min_logvar) * weight).sum()

    @torch.no_grad()
    def step(self, obs: torch.Tensor, action: torch.Tensor, generator: torch.Generator | None = None):
        """One model step: each row uses one elite drawn at random and a sample of its Gaussian.

        Returns ``(next_obs, reward or None)``.
        """
        mean, logvar = self(obs, action)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        sample = mean + noise * (0.5 * logvar).exp()
        pick = self.elite_index[
            torch.randint(len(self.elite_index), (len(obs),), generator=generator, device=obs.device)
        ]
        chosen = sample[pick, torch.arange(len(obs), device=obs.device)]
        next_obs = obs + chosen[:, : self.obs_dim]
        return next_obs, (chosen[:, self.obs_dim] if self.with_reward else None)

    @torch.no_grad()
    def mean_step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The elites' mean prediction of the next observation (for measuring model error)."""
        mean, _ = self(obs, action)
        return obs + mean[self.elite_index, :, : self.obs_dim].mean(0)

    @torch.no_grad()
    def mean_reward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The elites' mean prediction of the reward, shape ``(batch,)``; only for an ensemble that predicts one."""
        if not self.with_reward:
            raise ValueError("this ensemble predicts no reward (with_reward=False)")
        mean, _ = self(obs, action)
        return mean[self.elite_index, :, self.obs_dim].mean(0)


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor, beta: float = 0.0) -> torch.Tensor:
    """The Gaussian negative log-likelihood (less constants), averaged over rows and outputs and summed over
    members; with ``beta > 0`` each term is weighted by ``exp(beta * logvar)``, held constant (beta-NLL)."""
    nll = ((mean - target) ** 2) * torch.exp(-logvar) + logvar
    if beta > 0:
        nll = nll * torch.exp(beta * logvar.detach())
    return nll.mean(dim=(1, 2)).sum()


def ensemble_targets(data: Transitions, with_reward: bool) -> np.ndarray:
    """What the ensemble learns to predict for each row: ``s' - s``, and the reward beside it if ``with_reward``."""
    delta = data.next_obs - data.obs
    return np.concatenate([delta, data.reward[:, None]], 1) if with_reward else delta


def train_dynamics(
    data: Transitions, config: DynamicsConfig, with_reward: bool, seed: int, device: torch.device, progress=None
) -> tuple[DynamicsEnsemble, dict]:
    """Train an ensemble on ``data``; returns it and its training report (holdout MSE, epochs, updates)."""
    generator = torch.Generator(device=device).manual_seed(seed)  # its own: a cached ensemble is a function of seed
    obs = torch.as_tensor(data.obs, device=device)
    action = torch.as_tensor(data.action, device=device)
    target = torch.as_tensor(ensemble_targets(data, with_reward), dtype=torch.float32, device=device)
    perm = torch.randperm(len(obs), generator=generator, device=device)
    holdout, train = perm[: min(config.holdout, len(obs) // 5)], perm[min(config.holdout, len(obs) // 5) :]
    model = init_parameters(DynamicsEnsemble(obs.shape[1], action.shape[1], config, with_reward).to(device), generator)
    inputs = torch.cat([obs[train], action[train]], -1)
    model.input_mean.copy_(inputs.mean(0))
    model.input_std.copy_(inputs.std(0).clamp_min(1e-6))
    optimiser = fused_adam(model.parameters(), config.lr)
    best = torch.full((config.members,), float("inf"), device=device)
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    stale, epochs, history, started = 0, 0, [], time.perf_counter()
    while epochs < config.max_epochs and stale < config.patience:
        epochs += 1
        for _ in range(config.updates_per_epoch):
            idx = train[
                torch.randint(len(train), (config.members, config.batch_size), generator=generator, device=device)
            ]
            loss = model.loss(obs[idx], action[idx], target[idx])
            descend(optimiser, loss)
            if progress is not None:
                progress.update(1)
        errors = holdout_error(model, obs[holdout], action[holdout], target[holdout], config.holdout_score)
        history.append(float(errors.min()))
        improved = errors < best * 0.99
        if improved.any():
            _keep_members(best_state, model.state_dict(), improved)
            best = torch.where(improved, errors, best)
            stale = 0
        else:
            stale += 1
    model.load_state_dict(best_state)
    model.elite_index.copy_(torch.argsort(best)[: config.elites])
    mse = holdout_error(model, obs[holdout], action[holdout], target[holdout], "mean")
    report = {
        "holdout_mse": float(mse[model.elite_index].mean()),
        "holdout_mse_members": mse.tolist(),
        "holdout_score": config.holdout_score,
        "epochs": epochs,
        "updates": epochs * config.updates_per_epoch,
        "train_s": time.perf_counter() - started,
        "early_stopped": stale >= config.patience,
        "best_holdout_mse_by_epoch": history,  # of the holdout score
    }
    return model, report


@torch.no_grad()
def holdout_error(model: DynamicsEnsemble, obs, action, target, score: HoldoutScore = "mean") -> torch.Tensor:
    """Each member's squared error of its mean prediction, shape ``(members,)``: the mean over all outputs
    (``mean``), or the state outputs' mean plus the reward's (``state_and_reward``, with a reward head)."""
    mean, _ = model(obs, action)
    squared = (mean - target) ** 2
    if score == "mean" or not model.with_reward:
        return squared.mean(dim=(1, 2))
    return squared[..., : model.obs_dim].mean(dim=(1, 2)) + squared[..., model.obs_dim].mean(dim=1)


def _keep_members(best_state: dict, current: dict, improved: torch.Tensor) -> None:
    """Copy the improved members' slices (leading member axis) into the best snapshot."""
    for name, value in current.items():
        if value.dim() >= 1 and value.shape[0] == len(improved) and name not in ("input_mean", "input_std"):
            best_state[name][improved] = value[improved]
        elif name in ("max_logvar", "min_logvar", "input_mean", "input_std"):
            best_state[name].copy_(value)


def data_fingerprint(data: Transitions) -> str:
    """SHA-256 of the transitions a model is trained on."""
    digest = hashlib.sha256()
    for array in (data.obs, data.action, data.next_obs):
        digest.update(np.ascontiguousarray(array).tobytes())
    if data.reward is not None:
        digest.update(np.ascontiguousarray(data.reward).tobytes())
    return digest.hexdigest()


def cache_dir() -> Path:
    """``$OFFIRL_BENCH_CACHE/dynamics``, by default under ``~/.cache/offirl-bench``."""
    root = os.environ.get("OFFIRL_BENCH_CACHE", str(Path.home() / ".cache" / "offirl-bench"))
    return Path(root) / "dynamics"


def cache_path(data: Transitions, env_id: str, config: DynamicsConfig, with_reward: bool, seed: int) -> Path:
    """Where the ensemble trained on (data, seed, config) is cached, whether or not it is there yet."""
    key = hashlib.sha256(
        json.dumps(
            {
                "data": data_fingerprint(data),
                "config": config.cache_identity(),
                "reward": with_reward,
                "seed": seed,
                "version": CACHE_VERSION,
            },
            sort_keys=True,
        ).encode()
    ).hexdigest()[:20]
    return cache_dir() / f"{env_id}-{key}.pt"


def read_cached_dynamics(
    path: Path, data: Transitions, config: DynamicsConfig, with_reward: bool, device: torch.device
) -> tuple[DynamicsEnsemble, dict] | None:
    """The ensemble and report stored at ``path`` (a :func:`cache_path`), or None where it is missing or
    unreadable."""
    if not path.exists():
        return None
    try:
        blob = torch.load(path, map_location=device, weights_only=True)
        model = DynamicsEnsemble(data.obs.shape[1], data.action.shape[1], config, with_reward).to(device)
        model.load_state_dict(blob["state"])
    except Exception:  # noqa: BLE001 - an unreadable cache entry is simply retrained
        return None
    return model, {**blob["report"], "cached": True}


def cached_dynamics(
    data: Transitions,
    env_id: str,
    config: DynamicsConfig,
    with_reward: bool,
    seed: int,
    device: torch.device,
    use_cache: bool = True,
    logger=None,
) -> tuple[DynamicsEnsemble, dict]:
    """The trained ensemble for (data, seed, config), from the cache when there, trained and cached otherwise."""
    path = cache_path(data, env_id, config, with_reward, seed)
    cached = read_cached_dynamics(path, data, config, with_reward, device) if use_cache else None
    if cached is not None:
        return cached
    return train_and_cache_dynamics(path if use_cache else None, data, config, with_reward, seed, device, logger)


def train_and_cache_dynamics(
    path: Path | None,
    data: Transitions,
    config: DynamicsConfig,
    with_reward: bool,
    seed: int,
    device: torch.device,
    logger=None,
) -> tuple[DynamicsEnsemble, dict]:
    """Train the ensemble for (data, seed, config), with a progress bar where ``logger`` gives one, and save it to
    ``path`` (its :func:`cache_path`; ``None``: not saved)."""
    total = config.max_epochs * config.updates_per_epoch
    bar = logger.progress(total, "dynamics ensemble") if logger is not None else None
    model, report = train_dynamics(data, config, with_reward, seed, device, bar)
    if bar is not None:
        bar.close()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_torch_atomically({"state": model.state_dict(), "report": report}, path)
    return model, {**report, "cached": False}


def rollout_error(
    model: DynamicsEnsemble, data: Transitions, env_id: str, horizon: int = 5, starts: int = 100, seed: int = 0
) -> dict:
    """Mean squared error of ``horizon``-step open-loop model rollouts against the real simulator.

    Start states and action sequences come from the data (episodes with at
    least ``horizon`` steps left); the model uses its elites' mean prediction.
    """
    from baselines.mujoco_state import real_rollouts

    rng = np.random.default_rng(seed)
    same_episode = np.ones(len(data), dtype=bool)
    for k in range(1, horizon):
        shifted = np.roll(data.episode_id, -k)
        same_episode &= shifted == data.episode_id
    same_episode[-horizon:] = False
    candidates = np.flatnonzero(same_episode & ~data.terminated)
    picked = rng.choice(candidates, min(starts, len(candidates)), replace=False)
    actions = np.stack([data.action[picked + k] for k in range(horizon)], 1)
    real = real_rollouts(env_id, data.obs[picked].astype(np.float64), actions)
    device = model.input_mean.device
    obs = torch.as_tensor(data.obs[picked], device=device)
    done = torch.zeros(len(obs), dtype=torch.bool, device=device)
    predicted = []
    terminated = termination_fn(env_id)
    for k in range(horizon):
        obs = torch.where(done[:, None], obs, model.mean_step(obs, torch.as_tensor(actions[:, k], device=device)))
        done |= terminated(obs)
        predicted.append(obs.cpu().numpy())
    errors = ((np.stack(predicted, 1) - real) ** 2).mean(axis=(0, 2))
    return {"mse_by_step": errors.tolist(), "mse_5_step": float(errors[-1]), "starts": int(len(picked))}
