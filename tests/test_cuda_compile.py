"""Every kernel module compiles for CUDA (sm_90, through Warp's bundled NVRTC), even without a GPU.

CI has no GPU, so this is where a CUDA-only construct (the warp collectives' native
snippets, local arrays) would first fail to build. It proves compilation, not results:
the ``gpu`` tests run the kernels.
"""

import pytest
import torch
import warp as wp

from warpgs.kernels import neighbors, pointconv, raster, rigid, voxel
from warpgs.utils.bridge import init_warp, typed_kernel


def _nvrtc_archs():
    """The CUDA architectures this Warp build's NVRTC targets (a Warp internal; none if it moves)."""
    init_warp()
    try:
        return wp._src.context.runtime.nvrtc_supported_archs or ()
    except AttributeError:
        return ()


@pytest.mark.skipif(90 not in _nvrtc_archs(), reason="this Warp build has no NVRTC for sm_90")
@pytest.mark.parametrize("module", [raster, pointconv, neighbors, rigid, voxel], ids=lambda m: m.__name__)
def test_kernel_module_compiles_for_cuda(module, tmp_path):
    for name in dir(module):  # the float32 / float64 overloads the ops launch
        kernel = getattr(module, name)
        if isinstance(kernel, wp.Kernel) and kernel.is_generic:
            for dtype in (torch.float32, torch.float64):
                typed_kernel(kernel, dtype)
    (ptx,) = wp.compile_aot_module(module, arch=90, module_dir=tmp_path, use_ptx=True)
    text = ptx.read_bytes()
    assert b".target sm_90" in text
    if module in (raster, pointconv, neighbors):  # the warp-cooperative passes (backward, knn merge)
        assert b"shfl.sync" in text
