"""Suite-wide settings. Under pytest-xdist (``make test`` runs 2 workers on this project's 2-core machine) each
worker keeps torch to one intra-op thread, so two workers do not fight over the same cores; every result in the
project is the same with any number of threads (tests that need several threads set them themselves).

A shell without job control starts a background command (``make test &``) with SIGINT ignored, and Python then
leaves it ignored, in this process and in every one it starts. The tests that send a Ctrl-C need it handled, so the
suite puts Python's own handler back."""

import os
import signal

import torch

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
