"""Export a trained policy to one ONNX file: the graph of `service.model`'s contract plus the model card.

Energy models (irvs, ibc) export `EnergyNet.energy_and_grad`, the module training uses, with spectral norm
folded into the weights of a copy: the observation is projected once per state and broadcast over the
N chains, and the input gradient is the hand-written backward (torch's exporter cannot export autograd.grad).
Explicit models (bc, rvs, rvs-target) export their forward pass. The file is checked with
`onnx.checker.check_model(full_check=True)` and re-read with `service.model.load_model` before it is kept.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime
import torch
from torch import nn

from service.backends import openvino_version
from service.model import load_model, read_card
from service.protocol.card import (
    CARD_KEY,
    ModelCard,
    PrecisionCheck,
    ReturnInfo,
    TrainingInfo,
)
from service.protocol.host import cpu_features
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler
from trainer.algos import Algorithm, build_algorithm
from trainer.algos.ebm import EnergyPolicy
from trainer.algos.explicit import BCPolicy, RvSPolicy
from trainer.data.loaders import load_offline_dataset
from trainer.fit import split_episodes
from trainer.models.energy import EnergyNet
from trainer.models.layers import fold_spectral_norm
from trainer.ood import QUANTILE_STATES, energy_quantiles
from trainer.run import TrainedPolicy, load_policy

log = logging.getLogger(__name__)


def _check_servable(tmp: Path) -> None:
    """`load_model` on the file about to be kept, without its "loaded ..." line naming the temporary file."""
    model_log = logging.getLogger("service.model")
    level = model_log.level
    model_log.setLevel(max(level, logging.WARNING))
    try:
        load_model(tmp)
    finally:
        model_log.setLevel(level)


DEFAULT_OPSET = 17
PRODUCER = "irvs-trainer"


class EnergyGraph(nn.Module):
    """(obs raw [B, obs_dim], action [B, N, act_dim], ret [B, N, 1]) -> energy [B, N], grad_action, grad_ret."""

    def __init__(self, net: EnergyNet, act_dim: int, has_return: bool) -> None:
        super().__init__()
        self.net, self.act_dim, self.has_return = net, act_dim, has_return

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, *ret: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        feat = self.net.encode_obs(obs)
        y = torch.cat([action, ret[0]], dim=-1) if self.has_return else action
        energy, grad = self.net.energy_and_grad(feat, y)
        if self.has_return:
            return energy, grad[..., : self.act_dim], grad[..., self.act_dim :]
        return energy, grad


class BCGraph(nn.Module):
    """obs raw [B, obs_dim] -> action [B, act_dim] (normalised)."""

    def __init__(self, policy: BCPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)


class RvSGraph(nn.Module):
    """rvs: (obs, eta_inv [1]) -> action, ret [B], return_logits [B, num_atoms]; rvs-target: obs -> action, ret."""

    def __init__(self, policy: RvSPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor, *eta_inv: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.policy.learned_return:
            ret = self.policy.choose_return(obs, eta_inv[0])
            return self.policy.policy_action(obs, ret), ret, self.policy.return_logits(obs)
        # Broadcast the target over a dynamic batch (len(obs) would be traced as a constant).
        ret = torch.ones_like(obs[:, 0]) * self.policy.target_return
        return self.policy.policy_action(obs, ret), ret


def build_card(policy: TrainedPolicy, evaluation: dict[str, Any] | None = None) -> ModelCard:
    """The model card of a trained policy: shapes, units, sampler defaults and provenance (and, when given, how
    it was chosen and what it scored)."""
    config, norm, info = policy.config, policy.normalization, policy.dataset
    returns = None
    if config.uses_return:
        returns = ReturnInfo(
            definition=info.return_definition,
            horizon=max(1, info.horizon),
            low=norm.return_low,
            high=norm.return_high,
            scaling=config.data.return_scaling,
        )
    # rvs reads eta_inv from the sampler defaults too; bc and rvs-target have no sampler knob at all.
    sampler = config.inference if config.algo in ("irvs", "ibc", "rvs") else None
    energy = config.is_energy_model
    return ModelCard(
        algorithm=config.algo,
        obs_dim=info.obs_dim,
        act_dim=info.act_dim,
        obs_keys=info.obs_keys,
        action_low=list(norm.action_low),
        action_high=list(norm.action_high),
        obs_mean=list(norm.obs_mean),
        obs_std=list(norm.obs_std),
        returns=returns,
        sampler=sampler,
        width=config.network.width if energy else None,
        depth=config.network.depth if energy else None,
        dataset_id=info.dataset_id,
        env_id=info.env_id,
        env_kwargs=info.env_kwargs,
        ref_min_score=info.ref_min_score,
        ref_max_score=info.ref_max_score,
        training=TrainingInfo(
            steps=policy.step, seed=config.seed, config=portable_config(config.to_dict(), info.dataset_id)
        ),
        evaluation=evaluation,
    )


def portable_config(config: dict[str, Any], dataset_id: str | None) -> dict[str, Any]:
    """The training config as a card carries it to other machines: a dataset given as a path (where the data
    lay on the training machine) is recorded by its dataset id, or the folder's name; a Minari id stays."""
    dataset = str(config.get("dataset", ""))
    path = Path(dataset).expanduser()
    if dataset and (path.is_absolute() or path.exists()):
        config = {**config, "dataset": dataset_id or path.name}
    return config


def folded_copy(policy: TrainedPolicy) -> Algorithm:
    """A copy of the policy's networks in eval mode with spectral norm folded into plain weights.

    The copy is rebuilt from the config and loaded from the state dict rather than `copy.deepcopy`-ed: a deep
    copy of a parametrised module shares its generated class, and removing the parametrisation from the copy
    deletes the `weight` property of that class, which would break the training module too.
    """
    info = policy.dataset
    algorithm = build_algorithm(policy.config, info.obs_dim, info.act_dim, policy.normalization)
    algorithm.load_state_dict(policy.algorithm.state_dict())
    # Eval mode first: folding then takes W / sigma from the stored power-iteration vectors, no update.
    fold_spectral_norm(algorithm.eval())
    return algorithm


def export_graph(
    policy: TrainedPolicy,
) -> tuple[nn.Module, tuple[torch.Tensor, ...], list[str], list[str], dict]:
    """The module to trace (a folded copy rebuilt from the state dict), example inputs, input/output names and
    dynamic axes."""
    algorithm = folded_copy(policy)
    obs_dim, act_dim = policy.dataset.obs_dim, policy.dataset.act_dim
    batch, chains = 2, 3
    obs = torch.zeros(batch, obs_dim)
    b, bn = {0: "batch"}, {0: "batch", 1: "chains"}
    if isinstance(algorithm, EnergyPolicy):
        has_return = algorithm.uses_return
        module: nn.Module = EnergyGraph(algorithm.net, act_dim, has_return)
        action = torch.zeros(batch, chains, act_dim)
        if has_return:
            inputs = (obs, action, torch.zeros(batch, chains, 1))
            names_in, names_out = ["obs", "action", "ret"], ["energy", "grad_action", "grad_ret"]
        else:
            inputs = (obs, action)
            names_in, names_out = ["obs", "action"], ["energy", "grad_action"]
        axes = {"obs": b, "action": bn, "ret": bn, "energy": bn, "grad_action": bn, "grad_ret": bn}
    elif isinstance(algorithm, BCPolicy):
        module, inputs = BCGraph(algorithm), (obs,)
        names_in, names_out = ["obs"], ["action"]
        axes = {"obs": b, "action": b}
    elif isinstance(algorithm, RvSPolicy):
        module = RvSGraph(algorithm)
        if algorithm.learned_return:
            inputs = (obs, torch.tensor([float(policy.config.inference.eta_inv)]))
            names_in, names_out = ["obs", "eta_inv"], ["action", "ret", "return_logits"]
        else:
            inputs, names_in, names_out = (obs,), ["obs"], ["action", "ret"]
        axes = {"obs": b, "action": b, "ret": b, "return_logits": b}
    else:
        raise ValueError(
            f"cannot export algorithm {policy.config.algo!r}: no graph for {type(algorithm).__name__}"
        )
    axes = {k: v for k, v in axes.items() if k in names_in or k in names_out}
    return module.eval(), inputs, names_in, names_out, axes


def export_policy(
    policy: TrainedPolicy,
    out: Path | str,
    *,
    opset: int = DEFAULT_OPSET,
    evaluation: dict[str, Any] | None = None,
) -> Path:
    """Write `policy` to `out` as an ONNX file with its card (`evaluation`: the card's record of how the model was
    chosen and scored); return the path."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    module, inputs, names_in, names_out, axes = export_graph(policy)
    tmp = out.with_name(out.name + ".tmp")
    with torch.no_grad(), warnings.catch_warnings():
        # The legacy (TorchScript) exporter warns that it is deprecated; it handles dynamic axes of this
        # plain-tensor graph directly, with no extra dependency.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            inputs,
            str(tmp),
            input_names=names_in,
            output_names=names_out,
            dynamic_axes=axes,
            opset_version=opset,
            # Folding would store a transposed copy of each weight (forward uses W^T, the backward W).
            do_constant_folding=False,
            dynamo=False,
        )
    proto = onnx.load(str(tmp))
    proto.producer_name = PRODUCER
    proto.doc_string = f"irvs {policy.config.algo} policy exported from run {Path(policy.run_dir).name}"
    card = build_card(policy, evaluation)
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = CARD_KEY, card.to_json()
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(tmp))
    try:
        _check_servable(tmp)  # the service's own check: what is written must be servable
    except Exception:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(out)
    record_training_statistics(policy, out)
    log.debug(
        "exported %s (%d steps) to %s, %.2f MB",
        policy.config.algo,
        policy.step,
        out,
        out.stat().st_size / 1e6,
    )
    return out


def export_run(run_dir: Path | str, out: Path | str, *, opset: int = DEFAULT_OPSET) -> Path:
    """`trainer export RUN -o OUT`: load the run's policy and export it."""
    return export_policy(load_policy(run_dir), out, opset=opset)


def parity_error(policy: TrainedPolicy, path: Path | str, *, seed: int = 0) -> float:
    """Largest error of the exported graph against the training module, relative to the largest reference
    magnitude, over B in {1, 7} and N in {1, 16}: energy models against torch autograd of `EnergyNet.energy`
    (energy and both input gradients), explicit models against their torch forward pass."""
    session = load_model(path).session
    names = [o.name for o in session.get_outputs()]
    rng = np.random.default_rng(seed)
    algorithm, act_dim = policy.algorithm.eval(), policy.dataset.act_dim
    worst = 0.0
    for batch in (1, 7):
        obs = rng.normal(size=(batch, policy.dataset.obs_dim)).astype(np.float32)
        obs = obs * np.asarray(policy.normalization.obs_std, np.float32) + np.asarray(
            policy.normalization.obs_mean, np.float32
        )
        pairs: list[tuple[np.ndarray, np.ndarray]] = []
        if isinstance(algorithm, EnergyPolicy):
            net = algorithm.net
            for chains in (1, 16):
                y = rng.uniform(-1.05, 1.05, size=(batch, chains, net.y_dim)).astype(np.float32)
                feeds = {"obs": obs, "action": y[..., :act_dim]}
                if algorithm.uses_return:
                    feeds["ret"] = y[..., act_dim:]
                got = dict(zip(names, session.run(None, feeds), strict=True))
                y_t = torch.tensor(y, requires_grad=True)
                energy = net.energy(net.encode_obs(torch.from_numpy(obs)), y_t)
                (grad,) = torch.autograd.grad(energy.sum(), y_t)
                pairs.append((got["energy"], energy.detach().numpy()))
                pairs.append((got["grad_action"], grad[..., :act_dim].numpy()))
                if algorithm.uses_return:
                    pairs.append((got["grad_ret"], grad[..., act_dim:].numpy()))
        else:
            eta_inv = policy.config.inference.eta_inv
            feeds = {"obs": obs}
            if "eta_inv" in {i.name for i in session.get_inputs()}:
                feeds["eta_inv"] = np.array([eta_inv], dtype=np.float32)
            got = dict(zip(names, session.run(None, feeds), strict=True))
            want = algorithm.act(torch.from_numpy(obs), SamplerSpec(eta_inv=eta_inv))
            pairs.append((got["action"], want.action.numpy()))
            if want.ret is not None:
                pairs.append((got["ret"], want.ret.numpy()))
        for have, ref in pairs:
            worst = max(worst, float(np.abs(have - ref).max() / max(float(np.abs(ref).max()), 1e-12)))
    return worst


# ------------------------------------------------------------------------------------- reduced precisions

# Bars a reduced precision must meet on the dataset's states to be recorded in the card: the energy ranking
# agreement, and the chosen-action error (same chains and noise as fp32) no larger than the fp32 sampler's own
# spread (fp32 against fp32 with other initial chains and noise), both at the 90th percentile over states.
MIN_RANKING_AGREEMENT = 0.95


class PrecisionCheckFailed(ValueError):
    """A reduced precision missed its bars; the file was written without recording it."""


def training_observations(policy: TrainedPolicy) -> np.ndarray:
    """Every observation of the episodes the policy trained on (its dataset less the held-out episodes of
    `data.validation_fraction`, split as `trainer fit` split them)."""
    dataset = load_offline_dataset(policy.config.dataset)
    train, _ = split_episodes(dataset, policy.config.data.validation_fraction, policy.config.seed)
    return np.concatenate([e.observations for e in train.episodes]).astype(np.float32)


def draw_states(obs: np.ndarray, count: int, *, seed: int = 0) -> np.ndarray:
    """`count` of `obs`, drawn without replacement (seeded)."""
    rng = np.random.default_rng(seed)
    return obs[rng.choice(len(obs), size=min(count, len(obs)), replace=False)]


def dataset_states(policy: TrainedPolicy, count: int = 256, *, seed: int = 0) -> np.ndarray:
    """`count` observations of the episodes the policy trained on, drawn without replacement (seeded)."""
    return draw_states(training_observations(policy), count, seed=seed)


def check_precision(
    path: Path | str,
    states: np.ndarray,
    precision: str,
    *,
    chains: int = 64,
    steps: int | None = None,
    seed: int = 0,
    min_ranking_agreement: float = MIN_RANKING_AGREEMENT,
    max_action_error_p90: float | None = None,
) -> PrecisionCheck:
    """Hold `precision` (served by the service's own engine) to fp32 on `states`:

    - ranking agreement: for each state, the energies of `chains` chains uniform in the box, ordered by both
      precisions; the fraction of chain pairs in the same order (1: the same ranking);
    - action error: the full sampler run at both precisions from the same initial chains and noise; per state the
      chosen action's largest coordinate difference in the normalised box, as a fraction of its width 2;
    - its bar (unless `max_action_error_p90` is given): the same error between two fp32 runs with different
      initial chains and noise, i.e. a reduced precision may move the chosen action no more than resampling does.
    """
    fp32 = load_model(path, threads=1, precision="fp32")
    reduced = load_model(path, threads=1, precision=precision)
    if reduced.precision != precision:
        raise PrecisionCheckFailed(f"cannot check {precision} on this machine: {reduced.precision_reason}")
    card = fp32.card
    spec = card.sampler.replace(num_samples=chains, steps=steps if steps is not None else card.sampler.steps)
    rng = np.random.default_rng(seed)
    low, high = spec.box
    dim = card.act_dim + (1 if card.algorithm == "irvs" else 0)
    agree, errors, spread = [], [], []
    for start in range(0, len(states), 32):
        obs = np.ascontiguousarray(states[start : start + 32], dtype=np.float32)
        y = rng.uniform(low, high, (len(obs), chains, dim)).astype(np.float32)
        feeds = {"obs": obs, "action": np.ascontiguousarray(y[..., : card.act_dim])}
        if dim > card.act_dim:
            feeds["ret"] = np.ascontiguousarray(y[..., card.act_dim :])
        e32 = fp32.engine.run(feeds)["energy"]
        elow = reduced.engine.run(feeds)["energy"]
        same = np.sign(e32[:, :, None] - e32[:, None, :]) == np.sign(elow[:, :, None] - elow[:, None, :])
        pairs = np.triu(np.ones((chains, chains), dtype=bool), 1)
        agree.extend(same[:, pairs].mean(axis=1).tolist())
        init = rng.uniform(low, high, (len(obs), chains, dim)).astype(np.float32)
        noise = rng.standard_normal((spec.steps, len(obs), chains, dim)).astype(np.float32)
        a32 = Sampler(fp32).sample(obs, spec, init=init.copy(), noise=noise).actions
        alow = Sampler(reduced).sample(obs, spec, init=init.copy(), noise=noise).actions
        init2 = rng.uniform(low, high, init.shape).astype(np.float32)
        noise2 = rng.standard_normal(noise.shape).astype(np.float32)
        again = Sampler(fp32).sample(obs, spec, init=init2, noise=noise2).actions
        span = np.asarray(card.action_high) - np.asarray(card.action_low)
        span = np.where(span > 0, span, 1.0)
        errors.extend((np.abs(alow - a32) / span).max(axis=1).tolist())
        spread.extend((np.abs(again - a32) / span).max(axis=1).tolist())
    ranking = float(np.mean(agree))
    p90 = float(np.percentile(errors, 90))
    spread_p90 = float(np.percentile(spread, 90))
    if max_action_error_p90 is None:
        max_action_error_p90 = spread_p90
    assert reduced.engine is not None
    return PrecisionCheck(
        precision=precision,
        passed=ranking >= min_ranking_agreement and p90 <= max_action_error_p90,
        states=len(states),
        chains=chains,
        steps=spec.steps,
        ranking_agreement=ranking,
        action_error_median=float(np.median(errors)),
        action_error_p90=p90,
        fp32_spread_p90=spread_p90,
        min_ranking_agreement=min_ranking_agreement,
        max_action_error_p90=max_action_error_p90,
        runtime=f"{reduced.engine.runtime} {_runtime_version(reduced.engine.runtime)}",
        cpu=cpu_features(),
    )


def _runtime_version(runtime: str) -> str:
    if runtime == "openvino":
        return openvino_version() or "?"
    return onnxruntime.__version__


def record_precisions(path: Path | str, checks: list[PrecisionCheck]) -> ModelCard:
    """Write the passing checks into the file's card (failing ones are not recorded); return the new card."""
    return update_card(
        path, lambda card: {"precisions": {**card.precisions, **{c.precision: c for c in checks if c.passed}}}
    )


def update_card(path: Path | str, changes: Callable[[ModelCard], dict[str, Any]]) -> ModelCard:
    """Rewrite the card of an exported file with `changes(card)` applied (checked servable); return the new card."""
    path = Path(path)
    proto = onnx.load(str(path))
    card = read_card(proto, path)
    card = ModelCard.model_validate({**card.model_dump(), **changes(card)})
    for entry in proto.metadata_props:
        if entry.key == CARD_KEY:
            entry.value = card.to_json()
    tmp = path.with_name(path.name + ".tmp")
    onnx.save(proto, str(tmp))
    _check_servable(tmp)
    tmp.replace(path)
    return card


def record_training_statistics(policy: TrainedPolicy, path: Path | str) -> ModelCard | None:
    """Write the card's observation range (the smallest and largest training observation per coordinate) and,
    for energy models, its energy quantiles (`trainer.ood`) on training states, for the service's
    out-of-distribution flag; None (with a warning) when the dataset cannot be read here: the file serves, and
    the flag measures observations from the card's mean and has no energy check."""
    try:
        obs = training_observations(policy)
    except (OSError, ValueError, KeyError) as exc:
        log.warning(
            "the training observations' range and energy quantiles are not recorded (the out-of-distribution "
            "flag measures from the card's mean, without an energy check): cannot read the dataset %s (%s)",
            policy.config.dataset,
            exc,
        )
        return None
    changes: dict[str, Any] = {"obs_low": obs.min(axis=0).tolist(), "obs_high": obs.max(axis=0).tolist()}
    if policy.config.is_energy_model:
        changes["energy_quantiles"] = energy_quantiles(path, draw_states(obs, QUANTILE_STATES))
    return update_card(path, lambda card: changes)


def validate_precisions(
    policy: TrainedPolicy, path: Path | str, precisions: list[str], **kwargs
) -> tuple[list[PrecisionCheck], list[str]]:
    """Check each reduced precision on the dataset's states and record the ones that pass in the card; return
    the recorded checks and one sentence per precision that failed (not recorded)."""
    precisions = [p for p in precisions if p != "fp32"]
    if not precisions:
        return [], []
    if not policy.config.is_energy_model:
        return [], [f"{policy.config.algo} is an explicit model: it is served in fp32 only"]
    states = dataset_states(policy)
    checks, failed = [], []
    for precision in precisions:
        try:
            check = check_precision(path, states, precision, **kwargs)
        except PrecisionCheckFailed as exc:
            failed.append(str(exc))
            continue
        checks.append(check)
        if not check.passed:
            failed.append(
                f"{precision} missed its bars (ranking agreement {check.ranking_agreement:.3f}, needs >= "
                f"{check.min_ranking_agreement}; action error p90 {check.action_error_p90:.3f} of the box, needs "
                f"<= {check.max_action_error_p90:.3f}, the fp32 sampler's own spread): not recorded"
            )
    record_precisions(path, checks)
    return [c for c in checks if c.passed], failed
