"""The model repository at run time: which versions are loaded, which take requests, and every change between.

A version is loaded, checked against its card, given its own batcher and warmed up before anything routes to
it; then the model's routes (version -> Runtime, replaced whole under the model's lock) switch to it at once.
A request picks its runtime and is queued on it under that same lock, so it lands either on the old routes or
on the new ones, never on a version that has stopped taking requests. A retired version answers everything it
accepted (its batcher drains as on SIGTERM), then is dropped. Each version has its own warm-start sessions, so
a session's chains never carry over to another version. A version that fails to load stays UNAVAILABLE with a
one-line reason (and is not tried again until its file changes, or a load call asks); what serves keeps
serving: a policy of the latest N counts only versions that loaded, so a bad new file leaves the old one up.

Model-control modes (Triton's): `none` loads what the repository holds at start and nothing after; `poll`
follows the folder every `poll_s` (a version whose file is still changing waits until it settles), and load and
unload calls act at once: a model unloaded by a call stays unloaded, whatever the folder holds, until a load
call names it again; `explicit` loads only what a load call names (and `load_at_start`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, TypeVar

from service.backends import DeviceUnavailable
from service.errors import NotFound, Overloaded, ServiceError
from service.metrics import ServiceMetrics
from service.model import ModelContractError, ServedModel, load_model
from service.protocol.repository import FileStamp, ModelFolder, VersionFile, scan_repository
from service.repository.config import ModelConfig
from service.repository.policy import VersionPolicy
from service.repository.states import ModelState, VersionStatus
from service.repository.watch import SettleClock
from service.runtime import Runtime
from service.settings import ServiceSettings
from service.turns import Turns

logger = logging.getLogger(__name__)

ControlMode = Literal["none", "poll", "explicit"]
T = TypeVar("T")
# The poller's shortest sleep (a file about to settle is looked at again this soon at the earliest).
_MIN_WAIT_S = 0.05


class LoadRefused(ServiceError):
    """A load or unload call the repository cannot do in its state (409): the mode takes no calls, the model is
    not in the folder, or no version of it loaded."""

    status = 409


@dataclass(frozen=True)
class RepositorySettings:
    # The folder (Triton's layout and/or flat *.onnx files); None when the service serves files by name.
    root: Path | None = None
    # Models given as files (`--model FILE`): name -> file, each version 1.
    files: dict[str, Path] = field(default_factory=dict)
    mode: ControlMode = "none"
    # Seconds between looks at the folder (mode poll).
    poll_s: float = 1.0
    # A file is loaded once it has not changed for this long (service.repository.watch).
    settle_s: float = 0.5
    # Versions served of a model whose config.json does not say (Triton's default: the newest one).
    policy: VersionPolicy = field(default_factory=VersionPolicy)
    # Most models with a loaded version at once; None: no bound.
    max_models: int | None = None
    # Most memory the loaded versions' graphs may take, in MB (each engine holds its own copy of the weights:
    # the file's size times the engines opened); None: no bound. A swap holds both versions until the old drains.
    max_model_mb: float | None = None
    # Mode explicit: the models loaded at start ("*": every one in the folder).
    load_at_start: tuple[str, ...] = ()

    @classmethod
    def from_service(cls, settings: ServiceSettings) -> RepositorySettings:
        """`--model-repository DIR` with its flags, or `--model FILE` as a repository of one (mode none)."""
        common = {
            "policy": VersionPolicy.parse(settings.version_policy),
            "max_models": settings.max_models,
            "max_model_mb": settings.max_model_mb,
            "mode": settings.model_control_mode,
            "poll_s": settings.repository_poll_s,
            "settle_s": settings.repository_settle_s,
            "load_at_start": tuple(settings.load_model),
        }
        if settings.model_repository is not None:
            return cls(root=settings.model_repository, **common)
        assert settings.model is not None
        # The file was named: it loads at start in every mode.
        common["load_at_start"] = common["load_at_start"] or ("*",)
        return cls(files={settings.served_name: settings.model}, **common)

    def __post_init__(self) -> None:
        if (self.root is None) == (not self.files):
            raise ValueError("a repository is a folder or a set of model files, exactly one of the two")
        if self.mode not in ("none", "poll", "explicit"):
            raise ValueError(f"the model-control mode is none, poll or explicit, got {self.mode!r}")
        if self.poll_s <= 0 or self.settle_s < 0:
            raise ValueError(f"poll_s must be > 0 and settle_s >= 0, got {self.poll_s} and {self.settle_s}")


@dataclass(eq=False)
class _Version:
    number: int
    path: Path
    stamp: FileStamp
    state: ModelState = ModelState.UNAVAILABLE
    reason: str = ""
    # The runtime serving this version (READY), or the one draining (UNLOADING), and the stamp of the file it
    # was loaded from.
    runtime: Runtime | None = None
    loaded: FileStamp | None = None
    # The stamp the file had when it failed to load (not tried again until it changes).
    failed: FileStamp | None = None
    # The estimated memory of its engines, MB (0 while nothing is loaded).
    mb: float = 0.0


@dataclass(eq=False)
class _Model:
    name: str
    versions: dict[int, _Version] = field(default_factory=dict)
    # Taken by every request while it picks a runtime and queues on it, and by every switch of `routes`.
    lock: threading.Lock = field(default_factory=threading.Lock)
    # The versions taking requests, newest first in `order`.
    routes: dict[int, Runtime] = field(default_factory=dict)
    order: tuple[int, ...] = ()
    # Unloaded by a call (or, in mode explicit, never loaded): left alone until a load call; and why.
    held: bool = False
    held_reason: str = "unloaded"
    # The configuration a load call sent (wins over config.json until the next load call).
    call_config: ModelConfig | None = None
    # The configuration its versions were last chosen and loaded with.
    config: ModelConfig | None = None
    # Why the model as a whole cannot be served (a name clash, a bad config.json), else "".
    problem: str = ""
    loading: bool = False


class ModelRepository:
    def __init__(
        self,
        repository: RepositorySettings,
        settings: ServiceSettings,
        *,
        metrics: ServiceMetrics | None = None,
        preloaded: dict[str, ServedModel] | None = None,
    ) -> None:
        """`preloaded`: files already loaded and checked (the CLI checks `--model FILE` before any port opens),
        by name; served as version 1 of that name."""
        self.config = repository
        self.settings = settings
        self.metrics = metrics or ServiceMetrics()
        self.turns = Turns()
        self._preloaded = dict(preloaded or {})
        self._models: dict[str, _Model] = {}
        # One change of the repository at a time (poller, load and unload calls); requests never take it.
        self._control = threading.RLock()
        self._settle = SettleClock(repository.settle_s)
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._next_look = repository.poll_s
        self._retiring: list[threading.Thread] = []
        self._draining = False
        self.started = False
        # Accepted requests of retired versions answered 503 at their drain deadline.
        self.dropped = 0
        # Called with (name, serving) when a model starts or stops having a version that takes requests.
        self.listeners: list[Callable[[str, bool], None]] = []

    # ----------------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Load what the mode loads at start (every failure is recorded, none is raised), then follow the folder
        in mode poll."""
        with self._control:
            found = self._scan()
            if self.config.mode == "explicit":
                names = set(self.config.load_at_start)
                for name in sorted(set(found) if "*" in names else names & set(found)):
                    self._reconcile(name, found[name], forced=True)
            self.reconcile()
            self.started = True
        self._preloaded.clear()
        if self.config.mode == "poll":
            self._poller = threading.Thread(target=self._poll, name="irvs-repository-poll", daemon=True)
            self._poller.start()

    def begin_drain(self) -> None:
        """SIGTERM: no more changes, every loaded version closes its intake under the one drain deadline."""
        self._stop.set()
        self._draining = True
        for runtime in self._runtimes():
            runtime.begin_drain()

    def stop(self) -> bool:
        """Answer what every loaded version accepted (503 past the drain deadline). True if none was dropped."""
        self.begin_drain()
        if self._poller is not None:
            self._poller.join(60)
        with self._control:
            # Retired versions are drained by their own threads (and count their own drops).
            runtimes = [r for m in self._models.values() for r in m.routes.values()]
        served = all([runtime.stop() for runtime in runtimes])
        for thread in list(self._retiring):
            thread.join(self.settings.drain_timeout_s + 5)
        with self._control:
            self.dropped += sum(runtime.batcher.dropped for runtime in runtimes)
        return served and self.dropped == 0

    @property
    def draining(self) -> bool:
        return self._draining

    def _runtimes(self) -> list[Runtime]:
        """Every runtime that holds requests: the routed ones and those draining."""
        routed = [r for m in list(self._models.values()) for r in list(m.routes.values())]
        draining = [
            v.runtime for m in list(self._models.values()) for v in list(m.versions.values()) if v.runtime
        ]
        return list({id(r): r for r in routed + draining}.values())

    # ----------------------------------------------------------------------------------------- requests

    def serving(self) -> list[str]:
        """Names of the models with a version taking requests."""
        # A copy first: a retired model may be forgotten by its drain thread meanwhile.
        return sorted(name for name, model in list(self._models.items()) if model.routes)

    def names(self) -> list[str]:
        """Every model the repository holds (ready or not)."""
        return sorted(self._models)

    def version_policy(self, name: str) -> VersionPolicy:
        """The policy `name`'s versions are chosen by: its load call's or config.json's, else the service's."""
        model = self._models.get(name)
        config = model.config if model is not None else None
        return (config.version_policy if config is not None else None) or self.config.policy

    def ready_versions(self, name: str) -> list[int]:
        """The versions of `name` taking requests, newest first."""
        model = self._models.get(name)
        return list(model.order) if model is not None else []

    def runtime(self, name: str | None = None, version: int | None = None) -> Runtime:
        """The runtime a request for (name, version) goes to now; NotFound / Overloaded saying why not."""
        model = self._model(name)
        return self._pick(model, version)

    def submit(
        self, name: str | None, version: int | None, queue: Callable[[Runtime], T]
    ) -> tuple[Runtime, T]:
        """Pick the runtime for (name, version) and run `queue(runtime)` (its checks and the batcher's submit,
        which never blocks) while the model's routes cannot change: the job lands on a version that takes it."""
        model = self._model(name)
        with model.lock:
            runtime = self._pick(model, version)
            return runtime, queue(runtime)

    def _model(self, name: str | None) -> _Model:
        if name is None:
            serving = self.serving()
            if len(serving) == 1:
                return self._models[serving[0]]
            if not serving:
                raise self._none_ready()
            raise _ModelRequired(
                f"this service serves several models ({', '.join(serving)}); name one with 'model'"
            )
        model = self._models.get(name)
        if model is None:
            known = sorted(self._models)
            raise NotFound(
                f"model {name!r} is not served here; this service serves {', '.join(map(repr, known)) or 'none'}"
            )
        return model

    def _pick(self, model: _Model, version: int | None) -> Runtime:
        routes, order = model.routes, model.order
        if version is None:
            if order:
                return routes[order[0]]
            if model.loading:
                raise Overloaded(f"model {model.name!r} is loading; retry shortly", retry_after_s=1)
            raise NotFound(f"model {model.name!r} has no version ready ({self._why_not(model)})")
        runtime = routes.get(version)
        if runtime is not None:
            return runtime
        entry = model.versions.get(version)
        if entry is not None and entry.state is ModelState.LOADING:
            raise Overloaded(
                f"version {version} of model {model.name!r} is loading; retry shortly", retry_after_s=1
            )
        state = f"{entry.state}: {entry.reason}" if entry is not None else "not in the repository"
        ready = ", ".join(str(v) for v in order) or "none"
        raise NotFound(
            f"version {version} of model {model.name!r} is not ready ({state}); ready versions: {ready}"
        )

    def _none_ready(self) -> ServiceError:
        if not self.started or any(m.loading for m in list(self._models.values())):
            return Overloaded("no model is ready yet (loading); retry shortly", retry_after_s=1)
        return NotFound("no model is ready on this service; the repository index says why")

    @staticmethod
    def _why_not(model: _Model) -> str:
        if model.problem:
            return model.problem
        reasons = [
            f"version {v.number}: {v.reason}"
            for v in sorted(model.versions.values(), key=lambda v: -v.number)
        ]
        return "; ".join(reasons[:3]) or "no version in the repository"

    def readiness(self, name: str | None = None, version: int | None = None) -> tuple[bool, str]:
        """The service's readiness (name None: every model with a ready version ready, at least one), or one
        model's (its newest ready version, or the version asked for)."""
        if self._draining:
            return False, "draining"
        if not self.started:
            return False, "loading models"
        if name is not None:
            try:
                return self.runtime(name, version).readiness()
            except ServiceError as exc:
                return False, exc.message
        serving = self.serving()
        if not serving:
            return False, "no model is ready"
        for served in serving:
            try:
                ok, why = self.runtime(served).readiness()
            except ServiceError as exc:  # retired between the two looks
                ok, why = False, exc.message
            if not ok:
                return False, why if len(serving) == 1 else f"{served}: {why}"
        return True, "ready"

    def index(self, ready_only: bool = False) -> list[VersionStatus]:
        """Every model and version with its state and reason, by name then version (Triton's index)."""
        rows: list[VersionStatus] = []
        for name, model in sorted(list(self._models.items())):
            if model.problem and not model.versions:
                rows.append(VersionStatus(name, None, ModelState.UNAVAILABLE, model.problem))
            for number, entry in sorted(list(model.versions.items())):
                state = ModelState.READY if number in model.routes else entry.state
                reason = "" if state is ModelState.READY else entry.reason
                rows.append(VersionStatus(name, number, state, reason))
        return [row for row in rows if row.state is ModelState.READY] if ready_only else rows

    # ------------------------------------------------------------------------------------- load / unload

    def load(self, name: str, config: str | None = None) -> list[VersionStatus]:
        """A load call: (re)read `name` from the repository and serve its versions per its policy; `config`
        (Triton's JSON model configuration) replaces its config.json until the next load call. Raises
        LoadRefused when the mode does not take calls, the model is not in the repository, or no version of it
        is ready afterwards (each version's reason says why)."""
        self._check_calls("load")
        with self._control:
            folder = self._scan().get(name)
            if folder is None:
                raise LoadRefused(
                    f"model {name!r} is not in the repository ({self._where()}); add it there first"
                )
            model = self._models.setdefault(name, _Model(name))
            try:
                model.call_config = (
                    ModelConfig.from_json(config, name, f"the load call's config for {name!r}")
                    if config is not None
                    else None
                )
            except ValueError as exc:
                raise LoadRefused(str(exc)) from None
            model.held = False
            self._reconcile(name, folder, forced=True)
            if model.problem:
                # What serves keeps serving; the call says why nothing new was loaded.
                raise LoadRefused(f"model {name!r} did not load: {model.problem}")
            if not model.routes:
                raise LoadRefused(f"model {name!r} did not load: {self._why_not(model)}")
            if self.config.mode == "explicit":
                self.reconcile()  # the index lists what the folder holds now
            return [row for row in self.index() if row.name == name]

    def unload(self, name: str) -> None:
        """An unload call: `name` stops taking requests at once; each version answers what it accepted, then is
        dropped. Stays unloaded (the poller leaves it alone) until a load call names it."""
        self._check_calls("unload")
        with self._control:
            model = self._models.get(name)
            if model is None:
                raise LoadRefused(f"model {name!r} is not in the repository; nothing to unload")
            model.held, model.held_reason = True, "unloaded"
            self._switch(model, [], reason="unloaded")

    def _check_calls(self, what: str) -> None:
        if self.config.mode == "none":
            raise LoadRefused(
                f"explicit model {what} is not allowed in model-control mode none; start the service with "
                "--model-control-mode explicit or poll"
            )
        if self._draining:
            raise Overloaded("the service is shutting down; retry on another replica")

    def _where(self) -> str:
        return str(self.config.root) if self.config.root is not None else "the files given with --model"

    # --------------------------------------------------------------------------------------- reconcile

    def reconcile(self) -> None:
        """Bring every model in line with the folder (what mode none does at start and poll does each time)."""
        with self._control:
            found = self._scan()
            for name in sorted(set(found) | set(self._models)):
                if self.config.mode == "explicit" and name not in self._models:
                    # Listed in the index, loaded only by a load call.
                    self._models[name] = _Model(name, held=True, held_reason="not loaded")
                self._reconcile(name, found.get(name), forced=False)

    def _scan(self) -> dict[str, ModelFolder]:
        if self.config.root is not None:
            return scan_repository(self.config.root)
        found: dict[str, ModelFolder] = {}
        for name, path in self.config.files.items():
            try:
                found[name] = ModelFolder(name, {1: VersionFile(1, path, FileStamp.of(path))})
            except FileNotFoundError:
                found[name] = ModelFolder(name)
        return found

    def _reconcile(self, name: str, folder: ModelFolder | None, *, forced: bool) -> None:
        model = self._models.get(name)
        # Mode explicit changes what serves only on a call; a look at the folder only updates the index.
        listing = self.config.mode == "explicit" and not forced
        if folder is None:
            # Gone from the folder: stop serving it; forget it once nothing of it drains.
            if model is not None and listing and model.routes:
                return
            if model is not None:
                self._switch(model, [], reason="removed from the repository")
                if not any(v.runtime is not None for v in model.versions.values()):
                    del self._models[name]
            return
        if model is None:
            model = self._models[name] = _Model(name)
        model.problem = folder.problem or ""
        self._sync_versions(model, folder)
        if model.problem:
            return
        try:
            config = model.call_config or (
                ModelConfig.from_file(folder.config, name) if folder.config is not None else ModelConfig()
            )
        except ValueError as exc:
            model.problem = _one_line(exc)
            return
        if (model.held or listing) and not forced:
            reason = model.held_reason if model.held else "not loaded (a load call loads it)"
            for entry in model.versions.values():
                if entry.number not in model.routes and entry.runtime is None:
                    entry.state, entry.reason = ModelState.UNAVAILABLE, reason
            return
        model.config = config
        policy = config.version_policy or self.config.policy
        # Candidates: versions whose file has settled and did not fail as it is; a served version whose file is
        # changing, or whose new file failed, stays a candidate on the runtime it has ("kept": not reloaded).
        candidates: list[int] = []
        kept: set[int] = set()
        changing: set[int] = set()
        for number, entry in model.versions.items():
            routed = number in model.routes
            if number not in folder.versions:
                continue  # its file is gone: retired by the switch below, whatever the policy says
            if self.config.mode == "poll" and self.started and not forced:
                left = self._settle.left(entry.path, entry.stamp)
                if left > 0:
                    self._next_look = min(self._next_look, left)
                    if not routed:
                        entry.state, entry.reason = ModelState.UNAVAILABLE, "the file is still changing"
                        changing.add(number)
                        continue
                    kept.add(number)
            if entry.failed == entry.stamp and not forced:
                if not routed:
                    continue
                kept.add(number)
            candidates.append(number)
        while True:
            wanted = policy.select(candidates)
            stale = [v for v in wanted if v not in kept and not self._current(model, v)]
            if not stale:
                break
            for number in stale:
                if not self._load(model, model.versions[number], config):
                    if number in model.routes:
                        kept.add(number)
                    else:
                        candidates.remove(number)
                    break
        for entry in model.versions.values():
            chosen = entry.number in wanted or entry.number in changing
            if not chosen and entry.failed != entry.stamp and entry.runtime is None:
                entry.state, entry.reason = (
                    ModelState.UNAVAILABLE,
                    f"not chosen by the version policy ({policy})",
                )
        newest = max(wanted, default=None)
        self._switch(model, wanted, reason=f"retired: version {newest} serves now" if newest else "unloaded")

    def _sync_versions(self, model: _Model, folder: ModelFolder) -> None:
        """The versions on disk, with their current stamps; versions whose file is gone and that nothing serves
        are forgotten (a served one is retired by the switch that follows)."""
        for number, found in folder.versions.items():
            entry = model.versions.get(number)
            if entry is None:
                model.versions[number] = _Version(number, found.path, found.stamp)
            else:
                entry.path, entry.stamp = found.path, found.stamp
        for number in list(model.versions):
            if number not in folder.versions and model.versions[number].runtime is None:
                del model.versions[number]
        paths = {v.path for m in self._models.values() for v in m.versions.values()}
        self._settle.forget_others(paths)

    @staticmethod
    def _current(model: _Model, number: int) -> bool:
        """A runtime of this version, loaded from the file as it is now, takes requests."""
        entry = model.versions[number]
        return number in model.routes and entry.loaded == entry.stamp

    def _load(self, model: _Model, entry: _Version, config: ModelConfig) -> bool:
        """Load, check and warm up one version (the old routes keep serving meanwhile); False when it failed
        (the entry says why)."""
        refusal = self._limits(model, entry)
        if refusal:
            entry.state, entry.reason, entry.failed = ModelState.UNAVAILABLE, refusal, entry.stamp
            logger.warning("model %s version %d not loaded: %s", model.name, entry.number, refusal)
            return False
        if model.routes.get(entry.number) is None:
            entry.state, entry.reason = ModelState.LOADING, ""
        model.loading = True
        stamp = entry.stamp
        start = time.perf_counter()
        try:
            served = self._preloaded.pop(model.name, None) if entry.number == 1 else None
            if served is None or served.path != entry.path:
                served = load_model(
                    entry.path,
                    threads=self.settings.threads,
                    precision=self.settings.precision,
                    device=self.settings.device,
                )
            settings = (
                self.settings.model_copy(update=config.overrides) if config.overrides else self.settings
            )
            runtime = Runtime(
                served,
                settings,
                name=model.name,
                version=entry.number,
                metrics=self.metrics,
                turns=self.turns,
            )
            runtime.start()
        except (ModelContractError, DeviceUnavailable, ValueError) as exc:
            return self._failed(model, entry, stamp, _one_line(exc))
        except Exception as exc:  # a file no check foresaw must not take the repository down
            logger.exception("loading model %s version %d failed", model.name, entry.number)
            return self._failed(model, entry, stamp, f"{type(exc).__name__}: {_one_line(exc)}")
        finally:
            model.loading = False
        entry.failed = None
        logger.info(
            "model %s version %d ready in %.2f s (%s)",
            model.name,
            entry.number,
            time.perf_counter() - start,
            entry.path,
        )
        self._route(model, entry, runtime, stamp, _engine_mb(served))
        return True

    def _failed(self, model: _Model, entry: _Version, stamp: FileStamp, reason: str) -> bool:
        entry.failed = stamp
        if model.routes.get(entry.number) is None:
            entry.state, entry.reason = ModelState.UNAVAILABLE, reason
        logger.warning("model %s version %d failed to load: %s", model.name, entry.number, reason)
        return False

    def _route(self, model: _Model, entry: _Version, runtime: Runtime, stamp: FileStamp, mb: float) -> None:
        """A version just warmed up takes new requests at once (the newest ready version is the default); an
        older runtime of the same version number (a new file in its place) answers what it took, then goes."""
        old = model.routes.get(entry.number)
        was_serving = bool(model.routes)
        with model.lock:
            routes = dict(model.routes)
            routes[entry.number] = runtime
            model.routes = routes
            model.order = tuple(sorted(routes, reverse=True))
        entry.state, entry.reason = ModelState.READY, ""
        entry.runtime, entry.loaded, entry.mb = runtime, stamp, mb
        if old is not None:
            self._retire(model, None, old, "replaced by a new file of the same version")
        if not was_serving:
            self._tell(model.name, True)

    def _tell(self, name: str, serving: bool) -> None:
        for listener in list(self.listeners):
            try:
                listener(name, serving)
            except Exception:
                logger.exception("a listener of model %s's serving state failed", name)

    def _switch(self, model: _Model, wanted: list[int], reason: str) -> None:
        """Route requests to exactly the `wanted` versions (each already loaded); retire the rest."""
        was_serving = bool(model.routes)
        keep = {v: model.routes[v] for v in wanted if v in model.routes}
        gone = {v: r for v, r in model.routes.items() if v not in keep}
        if gone or len(keep) != len(model.routes):
            with model.lock:
                model.routes = keep
                model.order = tuple(sorted(keep, reverse=True))
        for number, runtime in gone.items():
            self._retire(model, model.versions.get(number), runtime, reason)
        if was_serving and not model.routes:
            self._tell(model.name, False)

    def _retire(self, model: _Model, entry: _Version | None, runtime: Runtime, reason: str) -> None:
        """`runtime` takes no new requests (it is out of the routes); its batcher answers what it accepted on a
        thread of its own, then it is dropped."""
        if entry is not None and entry.runtime is runtime:
            entry.state, entry.reason = ModelState.UNLOADING, reason
        logger.info("model %s version %d: %s; draining", model.name, runtime.version, reason)

        def drain() -> None:
            runtime.stop()
            runtime.metrics.retire()
            with self._control:
                self.dropped += runtime.batcher.dropped
                if entry is not None and entry.runtime is runtime:
                    entry.runtime, entry.loaded, entry.mb = None, None, 0.0
                    if entry.number not in model.routes:
                        entry.state, entry.reason = ModelState.UNAVAILABLE, reason
                    if entry.number not in self._disk_versions(model):
                        model.versions.pop(entry.number, None)
                if not model.versions and not model.routes and self._models.get(model.name) is model:
                    del self._models[model.name]
            logger.info("model %s version %d unloaded", model.name, runtime.version)

        thread = threading.Thread(
            target=drain, name=f"irvs-retire-{model.name}-{runtime.version}", daemon=True
        )
        self._retiring = [t for t in self._retiring if t.is_alive()] + [thread]
        thread.start()

    def _disk_versions(self, model: _Model) -> set[int]:
        try:
            folder = self._scan().get(model.name)
        except ValueError:
            return set()
        return set(folder.versions) if folder is not None else set()

    def _limits(self, model: _Model, entry: _Version) -> str:
        """Why loading `entry` would pass --max-models or --max-model-mb ("" when it would not)."""
        loaded = {m.name for m in self._models.values() if m.routes}
        bound = self.config.max_models
        if bound is not None and model.name not in loaded and len(loaded) >= bound:
            return (
                f"--max-models {bound}: {len(loaded)} models are loaded ({', '.join(sorted(loaded))}); unload one "
                "or raise the bound"
            )
        limit = self.config.max_model_mb
        if limit is None:
            return ""
        held = sum(v.mb for m in self._models.values() for v in m.versions.values())
        need = entry.stamp.size / 1e6 * (2 if (self.settings.threads or 2) > 1 else 1)
        if held + need > limit:
            return (
                f"--max-model-mb {limit:g}: this version needs about {need:.1f} MB beside the {held:.1f} MB loaded; "
                "unload a model or raise the bound"
            )
        return ""

    # ------------------------------------------------------------------------------------------ poller

    def _poll(self) -> None:
        while True:
            wait = max(min(self.config.poll_s, self._next_look), _MIN_WAIT_S)
            if self._stop.wait(wait):
                return
            self._next_look = self.config.poll_s
            try:
                self.reconcile()
            except ValueError as exc:  # the folder itself went away or cannot be read: say so, keep serving
                logger.warning("model repository: %s", exc)
            except Exception:
                logger.exception("model repository: a look at the folder failed")


class _ModelRequired(ServiceError):
    """A request without `model` on a service that serves several (422: it cannot be served as sent)."""

    status = 422


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:500] if text else type(exc).__name__


def _engine_mb(served: ServedModel) -> float:
    """Memory of a loaded version's graphs: the file's size once per distinct engine that holds its weights."""
    engines = {
        id(e) for e in (served.engine, served.tile_engine, served.reference_engine, served.step_engine) if e
    }
    size = served.path.stat().st_size if served.path.exists() else 0
    return size / 1e6 * max(len(engines), 1)
