"""kernels/launch.py: kernel arguments by the kernel's parameter names."""

import numpy as np
import pytest
import warp as wp

import warpgs.utils.bridge  # noqa: F401  (quiets Warp before init)
from warpgs.kernels import neighbors
from warpgs.kernels.launch import launch, parameter_names

wp.init()


@wp.kernel
def axpy_kernel(x: wp.array(dtype=float), y: wp.array(dtype=float), a: float, out: wp.array(dtype=float)):
    i = wp.tid()
    out[i] = a * x[i] * x[i] + y[i]


def _arrays(seed: int = 0):
    rng = np.random.default_rng(seed)
    return [wp.array(rng.standard_normal(16).astype(np.float32), dtype=float, device="cpu") for _ in range(2)]


def test_parameter_names_are_the_kernels():
    assert parameter_names(axpy_kernel) == ("x", "y", "a", "out")
    assert parameter_names(neighbors.grid_keys_kernel) == ("points", "inv_cell", "dim", "keys")


@pytest.mark.parametrize("inputs, outputs, message", [
    ({"x": 0, "y": 0, "alpha": 0}, {"out": 0}, r"axpy_kernel: no parameter 'alpha' \(its parameters: x, y, a, out\)"),
    ({"x": 0, "y": 0}, {"out": 0}, "axpy_kernel: missing parameter 'a'"),
    ({"x": 0, "y": 0, "a": 0, "out": 0}, {"out": 0}, "axpy_kernel: parameter 'out' given as an input and as an output"),
    ({"x": 0, "a": 0, "out": 0}, {"y": 0}, r"axpy_kernel: outputs must be its last parameters \(out\), got y"),
    ({"x": 0, "y": 0, "a": 0, "b": 0}, {"out": 0}, "axpy_kernel: no parameter 'b'"),
])
def test_wrong_names_are_a_type_error_naming_them(inputs, outputs, message):
    with pytest.raises(TypeError, match=message):
        launch(axpy_kernel, dim=16, inputs=inputs, outputs=outputs, device="cpu")


def test_named_launch_is_the_positional_launch():
    x, y = _arrays()
    named, positional = wp.zeros(16, dtype=float, device="cpu"), wp.zeros(16, dtype=float, device="cpu")
    launch(axpy_kernel, dim=16, inputs={"a": 2.5, "y": y, "x": x}, outputs={"out": named}, device="cpu")
    wp.launch(axpy_kernel, dim=16, inputs=[x, y, 2.5], outputs=[positional], device="cpu")
    assert np.array_equal(named.numpy(), positional.numpy())
    assert np.allclose(named.numpy(), 2.5 * x.numpy() ** 2 + y.numpy())
    # A recorded launch (what a CUDA graph or a replayed step keeps) takes the same lists.
    recorded = wp.zeros(16, dtype=float, device="cpu")
    cmd = launch(axpy_kernel, dim=16, inputs={"x": x, "y": y, "a": 2.5}, outputs={"out": recorded}, device="cpu",
                 record_cmd=True)
    assert isinstance(cmd, wp.Launch) and not recorded.numpy().any()
    cmd.launch()
    assert np.array_equal(recorded.numpy(), positional.numpy())


def test_named_adjoint_is_the_positional_adjoint():
    x, y = _arrays(1)
    out = wp.zeros(16, dtype=float, device="cpu")
    grad_out = wp.array(np.linspace(-1, 1, 16, dtype=np.float32), dtype=float, device="cpu")
    grads = {}
    for way in ("named", "positional"):
        gx, gy = wp.zeros(16, dtype=float, device="cpu"), wp.zeros(16, dtype=float, device="cpu")
        if way == "named":  # a gradient for x and y; none for the scalar a
            launch(axpy_kernel, dim=16, inputs={"x": x, "y": y, "a": 2.5}, outputs={"out": out},
                   adj_inputs={"y": gy, "x": gx}, adj_outputs={"out": grad_out}, adjoint=True, device="cpu")
        else:
            wp.launch(axpy_kernel, dim=16, inputs=[x, y, 2.5], outputs=[out], adj_inputs=[gx, gy, None],
                      adj_outputs=[grad_out], adjoint=True, device="cpu")
        grads[way] = gx.numpy(), gy.numpy()
    assert all(np.array_equal(a, b) for a, b in zip(grads["named"], grads["positional"]))
    assert np.allclose(grads["named"][0], 5.0 * x.numpy() * grad_out.numpy())
    assert np.array_equal(grads["named"][1], grad_out.numpy())
    with pytest.raises(TypeError, match=r"axpy_kernel: adj_outputs names 'x', not one of the launch's outputs \(out\)"):
        launch(axpy_kernel, dim=16, inputs={"x": x, "y": y, "a": 2.5}, outputs={"out": out},
               adj_outputs={"x": grad_out}, adjoint=True, device="cpu")
