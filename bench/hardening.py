"""The service under hostile and heavy traffic, measured against a real `irvs-service` process on loopback:

1. the small request that asks for half an hour of sampling (64 rows, 4096 chains, 1000 steps; 567 bytes with
   2-D observations): time to its 422;
2. a 1-row request with `deadline_ms` behind an admitted heavy request: its status and time to answer; behind
   many short steps (128x2 net) and behind the largest request the default budget admits on the 512x8 net, whose
   single Langevin step takes longer than the drain timeout;
3. a slow-connection flood (idle sockets and partial heads from one process) while /healthz is asked: answers
   and latency;
4. SIGTERM with 64 heavy requests in flight, and SIGTERM during that one long step: statuses, exit code and exit
   time against --drain-timeout-s + 2 s;
5. tritonclient (HTTP, defaults) and the kserve Python client (InferenceRESTClient, v2) against /act for the
   same seed: equal actions.

    python -m bench.hardening [--out bench/results/hardening.json] [--quick]

Prints a table and writes JSON (with the CPU flags and load averages). The suite's tests assert the behaviour
(ordering, counting); the timings live here.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from bench.common import ServiceProcess, cpu_flags, export_bench_model, machine, print_table, write_json

ROOT = Path(__file__).resolve().parents[1]


def refusal(model: Path, obs_dim: int, repeats: int) -> dict:
    svc = ServiceProcess(model, "--no-zenoh", capture=True)
    try:
        # As a user types it (spaces after separators, a final newline): 567 bytes with 2-D observations.
        body = json.dumps({"observations": [[0] * obs_dim] * 64, "num_samples": 4096, "steps": 1000}) + "\n"
        times, status, message = [], None, ""
        # The whole request in one write on a keep-alive connection: the server's time to refuse, without the
        # client's own head/body split (Nagle and delayed ACKs add ~40 ms to that).
        raw = (
            "POST /act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\n\r\n{body}"
        ).encode()
        probe = b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n"
        probe_times = []
        with socket.create_connection(("127.0.0.1", svc.port)) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            reader = sock.makefile("rb")

            def exchange(data: bytes) -> tuple[int, dict, float]:
                start = time.perf_counter()
                sock.sendall(data)
                code = int(reader.readline().split()[1])
                length = 0
                while (line := reader.readline()) not in (b"\r\n", b""):
                    if line.lower().startswith(b"content-length:"):
                        length = int(line.split(b":")[1])
                answer = json.loads(reader.read(length))
                return code, answer, 1000 * (time.perf_counter() - start)

            for _ in range(repeats):  # interleaved, so both see the same load
                status, answer, ms = exchange(raw)
                message = answer["error"]
                times.append(ms)
                probe_times.append(exchange(probe)[2])
        return {"body_bytes": len(body), "status": status, "error": message, "median_ms": statistics.median(times),
                "max_ms": max(times), "healthz_median_ms": statistics.median(probe_times),
                "ratio_to_healthz": statistics.median(times) / statistics.median(probe_times)}  # fmt: skip
    finally:
        svc.stop()


def behind_heavy(model: Path, obs_dim: int, deadline_ms: float) -> dict:
    svc = ServiceProcess(model, "--no-zenoh", "--max-batch", "64", capture=True)
    try:
        heavy = {"observations": [[0.5] * obs_dim] * 16, "num_samples": 1024, "steps": 50}
        done: dict = {}

        def send_heavy() -> None:
            start = time.perf_counter()
            resp = httpx.post(f"{svc.url}/act", json=heavy, timeout=600)
            done["heavy"] = (resp.status_code, 1000 * (time.perf_counter() - start))

        client = httpx.Client(base_url=svc.url, timeout=60)  # connected before the heavy request starts
        client.get("/healthz")
        worker = threading.Thread(target=send_heavy)
        worker.start()
        time.sleep(0.5)  # the heavy request is in the sampler
        small = {"observations": [[0.5] * obs_dim], "deadline_ms": deadline_ms}
        start = time.perf_counter()
        resp = client.post("/act", json=small)
        small_ms = 1000 * (time.perf_counter() - start)
        client.close()
        worker.join()
        return {"deadline_ms": deadline_ms, "small_status": resp.status_code, "small_ms": small_ms,
                "small_error": resp.json().get("error"), "heavy_status": done["heavy"][0],
                "heavy_ms": done["heavy"][1]}  # fmt: skip
    finally:
        svc.stop()


def _drain_line(err: str) -> str:
    return next((x.strip() for x in err.splitlines() if "answered 503 at the drain deadline" in x), "")


def long_step(model: Path, obs_dim: int, deadline_ms: float, drain_s: float) -> tuple[dict, dict]:
    """The largest request the default work budget admits on the 512x8 net (32 rows x 4096 chains x 2 steps,
    about a TFLOP per Langevin step: tens of seconds on a small CPU) in the sampler; a 1-row request with a
    deadline behind it; then SIGTERM while that step still runs (the exit must not wait for it)."""
    svc = ServiceProcess(model, "--no-zenoh", "--drain-timeout-s", str(drain_s), capture=True)
    heavy = {"observations": [[0.5] * obs_dim] * 32, "num_samples": 4096, "steps": 2}
    done: dict = {}

    def send_heavy() -> None:
        start = time.perf_counter()
        resp = httpx.post(f"{svc.url}/act", json=heavy, timeout=900)
        done["heavy"] = (resp.status_code, resp.json().get("error"), 1000 * (time.perf_counter() - start))

    client = httpx.Client(base_url=svc.url, timeout=60)  # connected before the heavy request starts
    client.get("/healthz")
    worker = threading.Thread(target=send_heavy)
    worker.start()
    time.sleep(2.0)  # the heavy request is admitted and in its first step
    heavy_running = "heavy" not in done
    start = time.perf_counter()
    resp = client.post("/act", json={"observations": [[0.5] * obs_dim], "deadline_ms": deadline_ms})
    small_ms = 1000 * (time.perf_counter() - start)
    client.close()
    heavy_running = heavy_running and "heavy" not in done
    start = time.monotonic()
    svc.proc.send_signal(signal.SIGTERM)
    _, err = svc.proc.communicate(timeout=900)
    exit_s = time.monotonic() - start
    worker.join()
    behind = {"heavy": "32 x 4096 x 2", "deadline_ms": deadline_ms, "heavy_running_throughout": heavy_running,
              "small_status": resp.status_code, "small_ms": small_ms, "small_error": resp.json().get("error")}  # fmt: skip
    stop = {"drain_timeout_s": drain_s, "heavy_status": done["heavy"][0], "heavy_error": done["heavy"][1],
            "heavy_ms": done["heavy"][2], "exit_code": svc.proc.returncode, "exit_after_sigterm_s": exit_s,
            "bound_s": drain_s + 2, "log_line": _drain_line(err)}  # fmt: skip
    return behind, stop


def flood(model: Path, sockets: int, probes: int) -> dict:
    # The default connection limit (1000): past it, the oldest connection still sending its head is closed.
    svc = ServiceProcess(model, "--no-zenoh", capture=True)
    held: list[socket.socket] = []
    try:
        for i in range(sockets):
            sock = socket.create_connection(("127.0.0.1", svc.port))
            if i % 2:
                sock.sendall(b"GET /healthz HTTP/1.1\r\nhost: x\r\n")
            held.append(sock)
        times, ok = [], 0
        with httpx.Client(base_url=svc.url, timeout=30) as client:
            for _ in range(probes):
                start = time.perf_counter()
                resp = client.get("/healthz", headers={"connection": "close"})
                times.append(1000 * (time.perf_counter() - start))
                ok += resp.status_code == 200
        return {"slow_sockets": sockets, "probes": probes, "healthz_200": ok, "median_ms": statistics.median(times),
                "max_ms": max(times)}  # fmt: skip
    finally:
        for sock in held:
            sock.close()
        svc.stop()


def drain(model: Path, obs_dim: int, requests: int, drain_s: float) -> dict:
    svc = ServiceProcess(
        model, "--no-zenoh", "--max-batch", "1", "--drain-timeout-s", str(drain_s), capture=True
    )
    codes: list[int | str] = []
    lock = threading.Lock()
    heavy = {"observations": [[0.5] * obs_dim], "num_samples": 512, "steps": 200}

    def call(i: int) -> None:
        try:
            code: int | str = httpx.post(f"{svc.url}/act", json={**heavy, "seed": i}, timeout=600).status_code
        except httpx.TransportError as exc:  # no answer at all: counted, never lost
            code = f"no answer ({type(exc).__name__})"
        with lock:
            codes.append(code)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(requests)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    with httpx.Client(base_url=svc.url, timeout=5) as client:
        while time.monotonic() < deadline:  # every request queued (or answered) but the one in the sampler
            text = client.get("/metrics").text
            # Summed over the versions served (the gauge is labelled by model and version).
            depth = sum(
                float(line.split()[-1]) for line in text.splitlines() if line.startswith("irvs_queue_depth{")
            )
            with lock:
                if depth + len(codes) >= requests - 1:
                    break
            time.sleep(0.05)
    start = time.monotonic()
    svc.proc.send_signal(signal.SIGTERM)
    _, err = svc.proc.communicate(timeout=120)
    exit_s = time.monotonic() - start
    for t in threads:
        t.join()
    counts = {str(c): codes.count(c) for c in sorted(set(codes), key=str)}
    return {"requests": requests, "drain_timeout_s": drain_s, "statuses": counts, "exit_code": svc.proc.returncode,
            "exit_after_sigterm_s": exit_s, "bound_s": drain_s + 2, "log_line": _drain_line(err)}  # fmt: skip


def triton_equal(model: Path, obs_dim: int) -> dict:
    # tritonclient (the dev extra) only for this check.
    import tritonclient.http as triton

    svc = ServiceProcess(model, "--no-zenoh", capture=True)
    try:
        obs = np.random.default_rng(0).standard_normal((4, obs_dim)).astype(np.float32)
        want = httpx.post(f"{svc.url}/act", json={"observations": obs.tolist(), "seed": 5}, timeout=60).json()
        client = triton.InferenceServerClient(url=svc.url.removeprefix("http://"))
        tensor = triton.InferInput("obs", list(obs.shape), "FP32")
        tensor.set_data_from_numpy(obs)
        got = client.infer("bench", [tensor], parameters={"seed": 5}).as_numpy("action")
        client.close()
        return {"rows": 4, "equal": bool(np.array_equal(got, np.asarray(want["actions"], dtype=np.float32)))}
    finally:
        svc.stop()


def kserve_equal(model: Path, obs_dim: int) -> dict:
    """The kserve Python client (InferenceRESTClient, v2, default binary tensors) against /act, same seed; the
    client runs in its own folder's interpreter path (tests/service/kserve_client.py)."""
    # tests/ is no installed package: only this check needs its helper, which installs the kserve client apart.
    from tests.service import kserve_client

    try:
        folder = kserve_client.install()
    except kserve_client.IndexUnreachable as exc:
        return {"rows": 4, "equal": None, "why": str(exc)[:300]}
    svc = ServiceProcess(model, "--no-zenoh", capture=True)
    try:
        obs = np.random.default_rng(1).standard_normal((4, obs_dim)).astype(np.float32)
        want = httpx.post(f"{svc.url}/act", json={"observations": obs.tolist(), "seed": 6}, timeout=60).json()
        probe = ROOT / "tests" / "service" / "kserve_rest_probe.py"
        done = kserve_client.run_with_client(
            folder, [str(probe), svc.url, "bench", "6", json.dumps(obs.tolist())], timeout=600
        )
        if done.returncode != 0:
            return {"rows": 4, "equal": False, "why": done.stderr[-300:]}
        got = json.loads(done.stdout.splitlines()[-1])["outputs"]["action"]
        equal = np.array_equal(
            np.asarray(got, dtype=np.float32), np.asarray(want["actions"], dtype=np.float32)
        )
        return {"rows": 4, "equal": bool(equal)}
    finally:
        svc.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.hardening", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "hardening.json")
    parser.add_argument("--quick", action="store_true", help="fewer repeats and requests (a smoke run)")
    args = parser.parse_args(argv)
    obs_dim = 59
    with tempfile.TemporaryDirectory() as tmp:
        paper = export_bench_model(Path(tmp) / "bench.onnx", 512, 8, obs_dim=obs_dim)
        # The request: 2-D observations (the didactic room), 64 rows, 4096 chains, 1000 steps.
        paper2 = export_bench_model(Path(tmp) / "two" / "bench.onnx", 512, 8, obs_dim=2, act_dim=2)
        small = export_bench_model(Path(tmp) / "small" / "bench.onnx", 128, 2, obs_dim=obs_dim)
        results = {
            "machine": {**machine(), "cpu_flags": cpu_flags(), "load_average_at_start": os.getloadavg()},
            "command": "python -m bench.hardening" + (" --quick" if args.quick else ""),
            "refusal_512x8_obs2": refusal(paper2, 2, 5 if args.quick else 20),
            "refusal_512x8": refusal(paper, obs_dim, 5 if args.quick else 20),
            "behind_heavy_128x2": behind_heavy(small, obs_dim, 500.0),
            "flood": flood(small, 300 if args.quick else 2000, 10 if args.quick else 50),
            "drain_512x8": drain(paper, obs_dim, 16 if args.quick else 64, 3.0),
            "tritonclient_128x2": triton_equal(small, obs_dim),
            "kserve_client_128x2": kserve_equal(small, obs_dim),
        }
        results["behind_long_step_512x8"], results["drain_long_step_512x8"] = long_step(paper2, 2, 500.0, 1.0)
    r = results
    behind, step = r["behind_long_step_512x8"], r["drain_long_step_512x8"]
    drained = r["drain_512x8"]
    rows = [
        *[
            [f"64x4096x1000 request ({r[k]['body_bytes']} B) refused", f"{r[k]['status']}",
             f"{r[k]['median_ms']:.2f} ms median, {r[k]['max_ms']:.2f} max ({r[k]['ratio_to_healthz']:.2f}x /healthz)", "< 100 ms"]
            for k in ("refusal_512x8_obs2", "refusal_512x8")
        ],
        ["1 row, deadline 500 ms, behind 16x1024x50 (128x2)", f"{r['behind_heavy_128x2']['small_status']}", f"{r['behind_heavy_128x2']['small_ms']:.1f} ms (heavy {r['behind_heavy_128x2']['heavy_ms']:.0f} ms)", "within deadline"],
        ["1 row, deadline 500 ms, behind 32x4096x2 (512x8)", f"{behind['small_status']}", f"{behind['small_ms']:.1f} ms (heavy in its step throughout: {behind['heavy_running_throughout']})", "within deadline"],
        [f"/healthz during {r['flood']['slow_sockets']} slow sockets", f"{r['flood']['healthz_200']}/{r['flood']['probes']} x 200", f"{r['flood']['median_ms']:.1f} ms median, {r['flood']['max_ms']:.1f} max", "keeps answering"],
        [f"SIGTERM, {drained['requests']} heavy in flight (512x8)", json.dumps(drained["statuses"]) + f" exit {drained['exit_code']}", f"exit after {drained['exit_after_sigterm_s']:.2f} s", f"<= {drained['bound_s']:.0f} s, no 500"],
        ["SIGTERM inside one long step (512x8)", f"{step['heavy_status']} exit {step['exit_code']}", f"exit after {step['exit_after_sigterm_s']:.2f} s", f"<= {step['bound_s']:.0f} s, no 500"],
        ["tritonclient defaults vs /act", str(r["tritonclient_128x2"]["equal"]), "same seed", "equal"],
        ["kserve InferenceRESTClient defaults vs /act", str(r["kserve_client_128x2"]["equal"]), "same seed", "equal"],
    ]  # fmt: skip
    print_table(["case", "status", "measured", "bar"], rows)
    print(
        f"cpu flags: {', '.join(results['machine']['cpu_flags']) or 'none of the AMX, AVX512 and VNNI flags'}"
    )
    results["machine"]["load_average_at_end"] = os.getloadavg()
    print(
        f"load average (1, 5, 15 min) at start {results['machine']['load_average_at_start']}, at end {os.getloadavg()}"
    )
    write_json(args.out, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
