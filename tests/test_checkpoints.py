"""Training checkpoints of a state replicated over the devices: written and read back exactly, and on CPU devices
written without a program per array and device (Orbax's replica-parallel slices)."""

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from unipr3d_jax.training.checkpoints import TrainCheckpoints


def _programs_built_during(action) -> list[str]:
    events = []

    def listen(event, _, **__):
        events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        action()
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return [e for e in events if e in ("/jax/core/compile/jaxpr_trace_duration",
                                       "/jax/core/compile/backend_compile_duration")]


def test_a_replicated_state_is_written_whole_and_read_back_exactly(tmp_path):
    mesh = jax.make_mesh((8,), ("data",), axis_types=(jax.sharding.AxisType.Auto,))
    rng = np.random.default_rng(0)
    # shapes no other test saves, so that a slice per device would have to be traced here
    state = {"kernel": rng.normal(size=(24, 40)).astype(np.float32), "bias": rng.normal(size=(40,)).astype(np.float32),
             "step": np.int32(7)}
    state = jax.device_put(state, NamedSharding(mesh, PartitionSpec()))
    checkpoints = TrainCheckpoints(tmp_path, every_steps=1, keep=2)
    assert _programs_built_during(lambda: checkpoints.save(1, state, {"epoch": 0}, "sha")) == []
    restored, data, frozen = checkpoints.restore(1, state)
    checkpoints.close()
    for name in state:
        np.testing.assert_array_equal(restored[name], state[name])
        assert restored[name].sharding == state[name].sharding
    assert data == {"epoch": 0} and frozen == "sha"
