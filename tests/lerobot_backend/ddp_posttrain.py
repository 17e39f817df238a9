"""`delock lerobot posttrain` on the tiny offline models, for tests/lerobot_backend's data-parallel check:
`python -m torch.distributed.run --standalone --nproc-per-node N tests/lerobot_backend/ddp_posttrain.py <flags>`
(or plain `python tests/lerobot_backend/ddp_posttrain.py <flags>` for one process). The tiny builders are
patched in every process (`tiny_lerobot`), nothing else differs from the command line."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from delock import cli  # noqa: E402
from delock.backends.lerobot.testing import tiny_lerobot  # noqa: E402

if __name__ == "__main__":
    torch.set_num_threads(1)
    with tiny_lerobot():
        cli.main(["lerobot", "posttrain", *sys.argv[1:]])
