"""Shared test settings: one torch thread (the Raspberry Pi budget, and stable timings on 2-core CI)."""

import torch

torch.set_num_threads(1)
