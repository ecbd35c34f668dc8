"""IRvS and IBC: an energy model over (a, G) given s (IRvS) or over a given s (IBC), trained with InfoNCE
against Langevin counter-examples, optionally with a gradient penalty.

    L = -log exp(-E(s, y+)) / (exp(-E(s, y+)) + sum_j exp(-E(s, y~_j)))  +  w * mean(max(0, ||dE/dy||_inf - m)^2)

The penalty's norm covers the action coordinates (`grad_penalty_coords="action"`, as IBC: dE/dG stays free) or
all of y, and is taken at the positive and the counter-examples (`grad_penalty_samples="all"`, as IBC) or at the
counter-examples only. Counter-examples y~ come from the current model by the Langevin sampler with eta_inv = 0
(no gradient through the chain): over all of y from uniform starts, or for `ebm.conditional_counter_examples` of
them (IRvS) over the action only, at the positive's G. At inference the chains descend the tilted energy
E - eta_inv * G (IRvS; eta_inv = 0 is IBC-style).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch.nn.utils import parametrize

from service.protocol.sampler import SamplerSpec
from trainer.algos.base import Algorithm, PolicyOutput
from trainer.algos.proposal import proposal_draws, proposal_log_density
from trainer.config import TrainConfig
from trainer.langevin import box_bounds, langevin, select_chains, uniform_init
from trainer.models.energy import EnergyNet
from trainer.models.layers import ObsStandardizer


class EnergyPolicy(Algorithm):
    is_energy_model = True

    def __init__(self, config: TrainConfig, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.name = config.algo
        self.uses_return = config.algo == "irvs"
        self.act_dim = act_dim
        self.y_dim = act_dim + (1 if self.uses_return else 0)
        self.ebm_config = config.ebm
        self.spectral_norm = config.network.spectral_norm
        self.net = EnergyNet(
            obs_dim,
            self.y_dim,
            config.network.width,
            config.network.depth,
            config.network.spectral_norm,
            config.network.activation,
        )

    def standardizer(self) -> ObsStandardizer:
        return self.net.standardize

    def _materialize_weights(self) -> None:
        # Inside parametrize.cached() the first access computes W / sigma and caches it. Touch every weight with
        # grad enabled first, so the no-grad Langevin chain does not cache graph-less copies.
        for module in self.net.modules():
            if parametrize.is_parametrized(module, "weight"):
                _ = module.weight

    def _chain_parts(
        self, feat: torch.Tensor, *, weights_fixed: bool
    ) -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
        """The halves of energy_and_grad a Langevin chain needs (its steps the gradient, its end the energy).
        Empty where a spectral-norm weight moves with each read (training mode outside parametrize.cached()):
        the energy-only half reads fewer times, which would move the power iteration differently."""
        if not weights_fixed and self.net.training and self.spectral_norm:
            return {}
        return {
            "grad_only": lambda y: self.net.input_grad(feat, y),
            "energy_only": lambda y: self.net.trunk_energy(feat, y),
        }

    def loss(
        self, obs: torch.Tensor, action: torch.Tensor, ret: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.ebm_config
        y_pos = torch.cat([action, ret], dim=1) if self.uses_return else action
        with parametrize.cached():
            self._materialize_weights()
            feat = self.net.encode_obs(obs)
            with torch.no_grad():
                feat_const = feat.detach()
                conditional = cfg.conditional_counter_examples if self.uses_return else 0
                y_neg = self._joint_counter_examples(
                    feat_const, cfg.num_counter_examples - conditional, generator
                )
                if conditional:
                    y_neg = torch.cat(
                        [y_neg, self._conditional_counter_examples(feat_const, ret, conditional, generator)],
                        dim=1,
                    )
                log_q = None
                if cfg.proposal_scale:
                    # The chains' ends centre the proposal; the counter-examples are its draws (module docstring).
                    low, high = (
                        b.to(obs.device) for b in box_bounds(self.y_dim, cfg.train_sampler, self.uses_return)
                    )
                    centres = y_neg
                    args = (cfg.proposal_scale, cfg.proposal_uniform, low, high)
                    y_neg = proposal_draws(centres, cfg.proposal_samples, *args, generator)
                    log_q = proposal_log_density(
                        torch.cat([y_pos.unsqueeze(1), y_neg], dim=1), centres, *args
                    )
            y_all = torch.cat([y_pos.unsqueeze(1), y_neg], dim=1)
            energy, grad = self.net.energy_and_grad(feat, y_all)
        labels = torch.zeros(len(obs), dtype=torch.long, device=obs.device)
        logits = -energy if log_q is None else -energy - log_q
        infonce = F.cross_entropy(logits, labels)
        loss = infonce
        penalised = grad if cfg.grad_penalty_samples == "all" else grad[:, 1:]
        if cfg.grad_penalty_coords == "action":
            penalised = penalised[..., : self.act_dim]
        penalty_norm = penalised.abs().amax(dim=-1)
        penalty = torch.relu(penalty_norm - cfg.grad_margin).pow(2).mean()
        if cfg.grad_penalty_weight:
            loss = loss + cfg.grad_penalty_weight * penalty
        with torch.no_grad():
            accuracy = (energy.argmin(dim=1) == 0).float().mean()
            grad_l2 = grad.norm(dim=-1)
            values = {
                "loss": loss,
                "infonce": infonce,
                "grad_penalty": penalty,
                "grad_norm_max": penalty_norm.max(),
                # ||dE/dy|| (L2) at the positives and the counter-examples: a net that cannot get steep shows here.
                "grad_norm_pos": grad_l2[:, 0].mean(),
                "grad_norm_neg": grad_l2[:, 1:].mean(),
                "energy_pos": energy[:, 0].mean(),
                "energy_neg": energy[:, 1:].mean(),
                # max - min energy over each state's positive and counter-examples, averaged over states.
                "energy_range": (energy.amax(dim=1) - energy.amin(dim=1)).mean(),
                "pos_is_lowest": accuracy,
            }
            if self.uses_return:
                values["grad_return_abs"] = grad[..., -1].abs().mean()
            # One copy to the host for all of them (on a GPU, one synchronisation per step, not eleven).
            stacked = torch.stack([v.detach().float() for v in values.values()]).tolist()
            metrics = dict(zip(values, stacked, strict=True))
        return loss, metrics

    def _joint_counter_examples(
        self, feat: torch.Tensor, count: int, generator: torch.Generator
    ) -> torch.Tensor:
        """[B, count, y_dim] Langevin chains over all of y from uniform starts (inside parametrize.cached())."""
        spec = self.ebm_config.train_sampler
        y0 = uniform_init(
            len(feat), count, self.y_dim, spec, generator, has_return=self.uses_return, device=feat.device
        )
        if not count:
            return y0
        y, _ = langevin(
            lambda y: self.net.energy_and_grad(feat, y),
            y0,
            spec,
            has_return=self.uses_return,
            eta_inv=0.0,
            generator=generator,
            **self._chain_parts(feat, weights_fixed=True),
        )
        return y

    def _conditional_counter_examples(
        self, feat: torch.Tensor, ret: torch.Tensor, count: int, generator: torch.Generator
    ) -> torch.Tensor:
        """[B, count, y_dim] counter-examples at the positive's G: Langevin chains over the action coordinates
        only, from uniform starts in the action box (inside parametrize.cached())."""
        spec = self.ebm_config.train_sampler
        g = ret.unsqueeze(1).expand(len(feat), count, 1)

        def with_g(a: torch.Tensor) -> torch.Tensor:
            return torch.cat([a, g], dim=-1)

        # The chain's steps need only dE/da and its end only E (the weights are fixed inside parametrize.cached()).
        def grad_only(a: torch.Tensor) -> torch.Tensor:
            return self.net.input_grad(feat, with_g(a))[..., : self.act_dim]

        def energy_only(a: torch.Tensor) -> torch.Tensor:
            return self.net.trunk_energy(feat, with_g(a))

        a0 = uniform_init(len(feat), count, self.act_dim, spec, generator, device=feat.device)
        a, _ = langevin(
            lambda a: (energy_only(a), grad_only(a)),
            a0,
            spec,
            has_return=False,
            eta_inv=0.0,
            generator=generator,
            grad_only=grad_only,
            energy_only=energy_only,
        )
        return with_g(a)

    @torch.no_grad()
    def sample_chains(
        self,
        obs: torch.Tensor,
        spec: SamplerSpec,
        generator: torch.Generator | None = None,
        *,
        start: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """All N final chains per state: (y [B, N, y_dim], energy [B, N]); used for plots of p(a, G | s).
        A `start` list receives (y0, energy at y0): the chains' starts, which ``select='sample'`` weighs."""
        feat = self.net.encode_obs(obs)
        y0 = uniform_init(
            len(obs),
            spec.num_samples,
            self.y_dim,
            spec,
            generator,
            has_return=self.uses_return,
            device=obs.device,
        )
        parts = self._chain_parts(feat, weights_fixed=False)
        if start is not None:
            # The same energies the numpy sampler has at its first step (its first evaluation is at y0); the
            # energy-only half where the chain uses one (no gradient is needed here).
            energy_at = parts.get("energy_only", lambda y: self.net.energy_and_grad(feat, y)[0])
            start.append((y0, energy_at(y0)))
        return langevin(
            lambda y: self.net.energy_and_grad(feat, y),
            y0,
            spec,
            has_return=self.uses_return,
            generator=generator,
            **parts,
        )

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, spec: SamplerSpec, generator: torch.Generator | None = None
    ) -> PolicyOutput:
        start: list[tuple[torch.Tensor, torch.Tensor]] | None = [] if spec.select == "sample" else None
        y, energy = self.sample_chains(obs, spec, generator, start=start)
        chosen, chosen_energy = select_chains(
            y,
            energy,
            has_return=self.uses_return,
            eta_inv=spec.eta_inv,
            rule=spec.select,
            generator=generator,
            start=start[0] if start else None,
        )
        return PolicyOutput(
            action=chosen[:, : self.act_dim],
            ret=chosen[:, -1] if self.uses_return else None,
            energy=chosen_energy,
        )
