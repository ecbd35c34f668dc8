"""Asks a served model for actions through the kserve Python client's `InferenceRESTClient` with its defaults
(RESTConfig names the v2 protocol: its default is v1's :predict), and prints as JSON what came back and what the
client sent. Run with the client's own folder on the module path (tests/service/kserve_client.py):

    python kserve_rest_probe.py URL NAME SEED OBS_JSON
"""

from __future__ import annotations

import asyncio
import json
import sys

import httpx
import numpy as np
from kserve import InferenceRESTClient, InferInput, InferRequest, RESTConfig
from kserve.protocol.infer_type import RequestedOutput


async def main(url: str, name: str, seed: int, rows: list[list[float]]) -> dict:
    obs = np.asarray(rows, dtype=np.float32)
    client = InferenceRESTClient(RESTConfig(protocol="v2"))
    sent: list[dict] = []
    received: list[dict] = []

    async def record(request: httpx.Request) -> None:
        if request.method == "POST":
            length = request.headers.get("inference-header-content-length")
            head = json.loads(request.content[: int(length)] if length else request.content)
            sent.append({"content_type": request.headers.get("content-type"), "header_length": length,
                         "body_bytes": len(request.content), "id": head.get("id")})  # fmt: skip

    async def answered(response: httpx.Response) -> None:
        if response.request.method == "POST":
            await response.aread()
            received.append({"status": response.status_code, "content_type": response.headers.get("content-type"),
                             "header_length": response.headers.get("inference-header-content-length")})  # fmt: skip

    # The client's own httpx client, watched: what its default infer() sends and what comes back.
    client._client.event_hooks["request"].append(record)
    client._client.event_hooks["response"].append(answered)

    def request(outputs: list[RequestedOutput] | None = None) -> InferRequest:
        tensor = InferInput("obs", list(obs.shape), "FP32")
        tensor.set_data_from_numpy(obs)  # the default: binary tensor data
        return InferRequest(name, [tensor], parameters={"seed": seed}, request_outputs=outputs)

    try:
        probes = {
            "live": await client.is_server_live(url),
            "ready": await client.is_server_ready(url),
            "model_ready": await client.is_model_ready(url, name),
        }
        answer = await client.infer(url, request(), model_name=name)
        # Outputs asked for by name as binary tensors: the answer's binary half is parsed too.
        binary = await client.infer(
            url,
            request([RequestedOutput("action", parameters={"binary_data": True})]),
            model_name=name,
        )
        try:
            await client.infer(url, request(), model_name="nope")
            wrong_name = None
        except Exception as exc:  # the client's own error for a 404: its type and message are the result
            wrong_name = f"{type(exc).__name__}: {exc}"
    finally:
        await client.close()
    return {
        **probes,
        "model_name": answer.model_name,
        "id": answer.id,
        "outputs": {out.name: out.as_numpy().tolist() for out in answer.outputs},
        "binary_outputs": {out.name: out.as_numpy().tolist() for out in binary.outputs},
        "wrong_name": wrong_name,
        "sent": sent,
        "received": received,
    }


if __name__ == "__main__":
    url, name, seed, rows = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
    print(json.dumps(asyncio.run(main(url, name, seed, rows))))
