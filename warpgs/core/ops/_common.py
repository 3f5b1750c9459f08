"""What more than one op of ``warpgs.core.ops`` shares."""

import torch

FLOATS = (torch.float32, torch.float64)  # the coordinate and feature dtypes the ops take
