"""An in-process policy: the service's own sampler on a local ONNX file, behind the same interface as the remote
clients (for tests, offline runs and checking a service's answers). Needs the service extra (onnxruntime); the
import is deferred so the rest of `clients` stays light."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from clients.policy import ActResult, SamplerSettings, as_observation_batch


class LocalPolicy:
    def __init__(
        self,
        model: str | Path,
        *,
        settings: SamplerSettings | None = None,
        threads: int | None = None,
        precision: str = "fp32",
    ) -> None:
        from service.model import load_model
        from service.sampler import Sampler

        self.model_path = Path(model)
        self._sampler = Sampler(load_model(self.model_path, threads=threads, precision=precision))
        self.settings = settings or SamplerSettings()
        self.name = self.model_path.stem

    def card(self) -> dict[str, Any]:
        """The model card as a dict (the same document GET /v1/model serves)."""
        return self._sampler.card.model_dump(mode="json")

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        start = time.monotonic()
        merged = self.settings.merged(**settings)
        spec = merged.apply(self._sampler.default_spec)
        out = self._sampler.sample(as_observation_batch(observations), spec, seed=merged.seed)
        elapsed = (time.monotonic() - start) * 1e3
        return ActResult(
            actions=out.actions,
            returns=out.returns,
            energies=out.energies,
            model=self.name,
            timing={"queue_ms": 0.0, "sampler_ms": elapsed},
            latency_ms=elapsed,
        )

    def reset(self) -> None:
        """Nothing to forget: sampling is stateless per call."""
