"""Suite-wide settings. Under pytest-xdist (``make test`` runs 2 workers on this project's 2-core machine) each
worker keeps torch to one intra-op thread, so two workers do not fight over the same cores; every result in the
project is the same with any number of threads (tests that need several threads set them themselves)."""

import os

import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
