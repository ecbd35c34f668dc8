"""`irvs-service` freezes what startup built out of the collector's reach; a server in a shared process does not."""

from __future__ import annotations

import gc
from pathlib import Path

from service.settings import ServiceSettings
from tests.service.conftest import LiveServer, free_port


def _served_once(model: Path, freeze_gc: bool) -> int:
    """The collector's frozen-object count once a server has started and answered one /act."""
    settings = ServiceSettings(model=model, port=free_port(), no_zenoh=True, threads=1)
    server = LiveServer(settings)
    server.server.freeze_gc = freeze_gc
    server.start()
    try:
        with server.client() as client:
            answer = client.post(
                "/act", json={"observations": [[0.0] * server.runtime.model.card.obs_dim], "seed": 0}
            )
        assert answer.status_code == 200, answer.text
        return gc.get_freeze_count()
    finally:
        server.stop()


def test_the_service_process_freezes_its_startup_heap_and_a_shared_process_is_left_alone(
    tiny_models: dict[str, Path],
) -> None:
    before = gc.get_freeze_count()
    assert _served_once(tiny_models["irvs"], freeze_gc=False) == before
    try:
        # The model, the app and the imported libraries: tens of thousands of objects at least.
        assert _served_once(tiny_models["irvs"], freeze_gc=True) > before + 10_000
    finally:
        gc.unfreeze()
