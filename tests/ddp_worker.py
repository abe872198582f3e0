"""Run by tests/test_ddp.py under torchrun: a few DDP training steps, then each rank writes what it has."""
import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist

from dcmm.data import MotionDataset
from dcmm.devices import init_distributed
from dcmm.models import DiscriminatorConfig, GeneratorConfig
from dcmm.train import TrainConfig, WindowSampler, train

out = Path(sys.argv[1])
torch.set_num_threads(1)
init_distributed()
rank, world = dist.get_rank(), dist.get_world_size()
ds = MotionDataset.load(out / "ds.safetensors")
cfg = TrainConfig(steps=6, batch=16, ckpt_every=100, preview_every=0, log_every=2,
                  generator=GeneratorConfig(latent_dim=8, widths=(16, 16, 8, 8, 8)),
                  discriminator=DiscriminatorConfig(widths=(8, 8, 8)))
batches = []
orig = WindowSampler.__call__
WindowSampler.__call__ = lambda self, gen: (batches.append(self.batch), orig(self, gen))[1]
st = train(ds, out / "run", cfg, progress=False)
g = torch.cat([p.detach().flatten() for p in st.G.parameters()])
(out / f"rank{rank}.json").write_text(json.dumps({"world": world, "g": g.tolist(), "batches": sorted(set(batches)),
                                                   "step": st.step}))
dist.destroy_process_group()
