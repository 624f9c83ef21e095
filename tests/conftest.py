import os
import sys

sys.path.insert(0, os.path.dirname(__file__))  # test helpers (hf_tiny.py)
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
