"""A model version's state, as Triton's repository index names them, with the reason it is in it."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class ModelState(StrEnum):
    # Loaded, warmed up and taking requests.
    READY = "READY"
    # Not served: failed to load (the reason says why), unloaded, or not picked by the version policy.
    UNAVAILABLE = "UNAVAILABLE"
    # Being read, checked and warmed up; not taking requests yet.
    LOADING = "LOADING"
    # Retired: no new requests; answering what it accepted, then closed.
    UNLOADING = "UNLOADING"


@dataclass(frozen=True)
class VersionStatus:
    name: str
    # None for a problem of the model as a whole (a name clash in the folder, a bad config.json).
    version: int | None
    state: ModelState
    # One line; empty when READY.
    reason: str = ""

    def index_entry(self) -> dict[str, str]:
        """The entry of the KServe v2 repository index (Triton's form: the version as a string)."""
        entry = {
            "name": self.name,
            "version": "" if self.version is None else str(self.version),
            "state": str(self.state),
        }
        if self.reason:
            entry["reason"] = self.reason
        return entry
