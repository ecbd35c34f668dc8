"""Langevin steps with the chains in device memory: the energy graph with the sampler's update appended, run by
ONNX Runtime on IO-bound device buffers, so a step copies only its noise to the GPU and nothing back.

On the CPU the sampler evaluates the graph and updates the chains in numpy. On a GPU that would copy the chains in
and the energies and gradients out on every step, so `--device cuda` serves energy models through a *step graph*
instead: the exported graph (energy and dE/dy) followed by the update the numpy sampler applies, in its order,

    u = clip(0.5 * (grad + tilt) + sigma * eps, -c, c);   y' = clip(y - alpha * u, low, high)

(the tilt on the return coordinate only), with inputs obs, action, [ret], eps [B, N, D], [tilt [B, 1, 1]] and the
scalars alpha, sigma, clip, low, high, [ret_low, ret_high]; outputs energy (at the input chains), next_action,
[next_ret]. `DeviceChains` holds two sets of chain buffers on the device and binds them both ways, so step k reads
one set and writes the other; the energies that select the chain come from one more pass over the last set. The
random draws stay on the host, per request segment, as on the CPU. The same classes run on the CPU provider,
where tests hold them to the numpy sampler.
"""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper

SCALARS = ("alpha", "sigma", "clip", "low", "high")
RETURN_SCALARS = ("ret_low", "ret_high")


def step_graph(data: bytes) -> bytes:
    """The energy graph of an energy model (irvs or ibc) with the Langevin update appended (see the module doc)."""
    proto = onnx.ModelProto()
    proto.ParseFromString(data)
    graph = proto.graph
    inputs = {i.name: i for i in graph.input}
    has_return = "ret" in inputs
    action_type = inputs["action"].type.tensor_type
    act_dim = action_type.shape.dim[2].dim_value
    dims = [d.dim_param or d.dim_value for d in action_type.shape.dim]
    dim = act_dim + int(has_return)
    new_inputs = [helper.make_tensor_value_info("eps", TensorProto.FLOAT, [dims[0], dims[1], dim])]
    new_inputs += [helper.make_tensor_value_info(name, TensorProto.FLOAT, []) for name in SCALARS]
    nodes = [
        helper.make_node("Neg", ["clip"], ["neg_clip"]),
        helper.make_node(
            "Constant", [], ["half"], value=helper.make_tensor("half", TensorProto.FLOAT, [], [0.5])
        ),
    ]
    slices = {"action": (0, act_dim)}
    if has_return:
        new_inputs.append(helper.make_tensor_value_info("tilt", TensorProto.FLOAT, [dims[0], 1, 1]))
        new_inputs += [helper.make_tensor_value_info(name, TensorProto.FLOAT, []) for name in RETURN_SCALARS]
        slices["ret"] = (act_dim, dim)
    for name, (start, end) in slices.items():
        bounds = [helper.make_tensor(f"{name}_{k}", TensorProto.INT64, [1], [v]) for k, v in
                  (("start", start), ("end", end), ("axis", 2))]  # fmt: skip
        graph.initializer.extend(bounds)
        nodes.append(helper.make_node("Slice", ["eps", *(b.name for b in bounds)], [f"eps_{name}"]))
        grad = f"grad_{name}"
        if name == "ret":
            nodes.append(helper.make_node("Add", [grad, "tilt"], ["ret_tilted"]))
            grad = "ret_tilted"
        low, high = ("ret_low", "ret_high") if name == "ret" else ("low", "high")
        # The numpy sampler's order: u = grad (+ tilt); u *= 0.5; u += eps * sigma; clip; y -= u * alpha; clip.
        nodes += [
            helper.make_node("Mul", [grad, "half"], [f"{name}_u0"]),
            helper.make_node("Mul", [f"eps_{name}", "sigma"], [f"{name}_noise"]),
            helper.make_node("Add", [f"{name}_u0", f"{name}_noise"], [f"{name}_u1"]),
            helper.make_node("Clip", [f"{name}_u1", "neg_clip", "clip"], [f"{name}_u"]),
            helper.make_node("Mul", [f"{name}_u", "alpha"], [f"{name}_move"]),
            helper.make_node("Sub", [name, f"{name}_move"], [f"{name}_moved"]),
            helper.make_node("Clip", [f"{name}_moved", low, high], [f"next_{name}"]),
        ]
    graph.node.extend(nodes)
    graph.input.extend(new_inputs)
    outputs = [o for o in graph.output if o.name == "energy"]
    outputs += [
        helper.make_tensor_value_info(f"next_{name}", TensorProto.FLOAT, [dims[0], dims[1], end - start])
        for name, (start, end) in slices.items()
    ]
    del graph.output[:]
    graph.output.extend(outputs)
    return proto.SerializeToString()


class StepEngine:
    """A session of the step graph on a device ("cuda" or "cpu"), from which `DeviceChains` are made."""

    def __init__(self, session: ort.InferenceSession, device: str, device_id: int = 0) -> None:
        self.session, self.device, self.device_id = session, device, device_id
        self.has_return = "ret" in {i.name for i in session.get_inputs()}

    def chains(self, batch: int, chains: int, obs_dim: int, act_dim: int) -> DeviceChains:
        return DeviceChains(self, batch, chains, obs_dim, act_dim)


class DeviceChains:
    """Device buffers for one (B, N) shape, bound twice (set 0 -> set 1 and back)."""

    def __init__(self, engine: StepEngine, batch: int, chains: int, obs_dim: int, act_dim: int) -> None:
        self.engine = engine
        shape = (batch, chains)
        names = ["action"] + (["ret"] if engine.has_return else [])
        dims = {"action": act_dim, "ret": 1}

        def on_device(dims_: tuple[int, ...]) -> ort.OrtValue:
            return ort.OrtValue.ortvalue_from_shape_and_type(
                dims_, np.float32, engine.device, engine.device_id
            )

        self.obs = on_device((batch, obs_dim))
        self.eps = on_device((*shape, act_dim + int(engine.has_return)))
        self.energy = on_device(shape)
        self.sets = [{n: on_device((*shape, dims[n])) for n in names} for _ in range(2)]
        self.tilt = on_device((batch, 1, 1)) if engine.has_return else None
        # Scalars stay host memory the engine reads in place: alpha changes every step at no copy cost here.
        self.scalars = {n: np.zeros((), dtype=np.float32) for n in SCALARS + RETURN_SCALARS}
        self.bindings = []
        # The host scalars' OrtValues must outlive the bindings that point at them.
        self._scalar_values = {n: ort.OrtValue.ortvalue_from_numpy(v) for n, v in self.scalars.items()}
        for source, target in ((0, 1), (1, 0)):
            binding = engine.session.io_binding()
            binding.bind_ortvalue_input("obs", self.obs)
            binding.bind_ortvalue_input("eps", self.eps)
            for name in names:
                binding.bind_ortvalue_input(name, self.sets[source][name])
                binding.bind_ortvalue_output(f"next_{name}", self.sets[target][name])
            if self.tilt is not None:
                binding.bind_ortvalue_input("tilt", self.tilt)
            for name in SCALARS + (RETURN_SCALARS if engine.has_return else ()):
                binding.bind_ortvalue_input(name, self._scalar_values[name])
            binding.bind_ortvalue_output("energy", self.energy)
            self.bindings.append(binding)
        self.current = 0

    def load(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        ret: np.ndarray | None,
        tilt: np.ndarray | None,
        bounds: dict[str, float],
    ) -> None:
        """One upload per call: observations, initial chains, tilts; the spec's constants (sigma, clip, boxes)."""
        self.obs.update_inplace(obs)
        self.sets[0]["action"].update_inplace(action)
        if ret is not None and tilt is not None and self.tilt is not None:
            self.sets[0]["ret"].update_inplace(ret)
            self.tilt.update_inplace(tilt)
        for name, value in bounds.items():
            self.scalars[name][...] = value
        self.current = 0

    def step(self, eps: np.ndarray, alpha: float) -> None:
        """One Langevin step on the device: the noise goes up, nothing comes back."""
        self.eps.update_inplace(np.ascontiguousarray(eps, dtype=np.float32))
        self.scalars["alpha"][...] = alpha
        self.engine.session.run_with_iobinding(self.bindings[self.current])
        self.current = 1 - self.current

    def energies(self) -> np.ndarray:
        """The last pass's energies (of the chains it read), copied to the host."""
        return self.energy.numpy()

    def finish(self, action: np.ndarray, ret: np.ndarray | None, energy: np.ndarray) -> None:
        """The chains and their energies (one more pass, zero step) into the host arrays, for the selection."""
        self.scalars["alpha"][...] = 0.0
        self.engine.session.run_with_iobinding(self.bindings[self.current])
        chains = self.sets[self.current]
        action[...] = chains["action"].numpy()
        if ret is not None:
            ret[...] = chains["ret"].numpy()
        energy[...] = self.energy.numpy()
