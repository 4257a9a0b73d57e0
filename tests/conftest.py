"""Shared pytest fixtures and settings for the oig-nerfstudio test suite."""

import os

# No test may reach the network: pretrained weights are never downloaded in tests.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
