import os

import pytest
import torch

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
os.environ.setdefault("RL_WARNINGS", "False")


@pytest.fixture(autouse=True)
def _single_thread():
    # tests run on 2 cores; one intra-op thread keeps them predictable
    import faiss

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    faiss.omp_set_num_threads(1)
    yield
    torch.set_num_threads(n)
