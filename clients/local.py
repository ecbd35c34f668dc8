"""An in-process policy: the service's own sampler on a local ONNX file, behind the same interface as the remote
clients (for tests, offline runs and checking a service's answers). Needs the service extra (onnxruntime); the
import is deferred so the rest of `clients` stays light."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.policy import ActResult, SamplerSettings, as_observation_batch
from service.protocol.ood import OOD_SIGMA, OodRule

if TYPE_CHECKING:
    from service.sessions import SessionConfig


class LocalPolicy:
    def __init__(
        self,
        model: str | Path,
        *,
        settings: SamplerSettings | None = None,
        threads: int | None = None,
        precision: str = "fp32",
        sessions: SessionConfig | None = None,
        ood_quantile: float | None = None,
        ood_sigma: float = OOD_SIGMA,
    ) -> None:
        """`sessions`: warm starts for requests with a session id, kept as the service keeps them (default
        settings; a request's session is honoured either way). `ood_quantile`: flag rows out of distribution as
        `irvs-service --ood-quantile` and `--ood-sigma` do (None: no flag; 0: the observation check alone)."""
        # Here, not at the top: these pull in onnxruntime (the service extra), which the rest of clients avoids.
        from service.model import load_model
        from service.sampler import Sampler
        from service.sessions import SessionConfig, SessionStore

        self.model_path = Path(model)
        self._sampler = Sampler(load_model(self.model_path, threads=threads, precision=precision))
        self.settings = settings or SamplerSettings()
        self.name = self.model_path.stem
        self._sessions = SessionStore(sessions or SessionConfig())
        card = self._sampler.card
        if ood_quantile and card.is_energy_model and card.energy_quantiles is None:
            raise ValueError(f"{self.model_path} records no energy quantiles: re-export it to flag states")
        self._ood = None if ood_quantile is None else OodRule.from_card(card, ood_quantile, ood_sigma)

    def card(self) -> dict[str, Any]:
        """The model card as a dict (the same document GET /v1/model serves)."""
        return self._sampler.card.model_dump(mode="json")

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        from service.sampler import segment_for  # onnxruntime, as in __init__

        start = time.monotonic()
        merged = self.settings.merged(**settings)
        spec = merged.apply(self._sampler.default_spec)
        obs = as_observation_batch(observations)
        sampler = self._sampler
        segment = segment_for(len(obs), spec.eta_inv, merged.seed)
        if sampler.is_energy:
            self._sessions.prepare(segment, merged.session, spec.num_samples, sampler.y_dim)
        out = sampler.sample_segments(obs, spec, [segment])
        if out.kept is not None:
            self._sessions.record(merged.session, out.kept[0])
        elapsed = (time.monotonic() - start) * 1e3
        return ActResult(
            actions=out.actions,
            returns=out.returns,
            energies=out.energies,
            model=self.name,
            timing={
                "queue_ms": 0.0,
                "sampler_ms": elapsed,
                "steps": out.steps,
                **({"warm_rows": out.warm_rows[0]} if merged.session and out.warm_rows else {}),
            },
            latency_ms=elapsed,
            ood=None
            if self._ood is None
            else self._ood.flags(
                obs,
                out.energies,
                at_defaults=spec == sampler.default_spec
                and out.steps >= spec.steps
                and not any(out.warm_rows or ()),
            ),
        )

    def reset(self) -> None:
        """Nothing to forget: warm starts are per session id, and the ids are the caller's."""
