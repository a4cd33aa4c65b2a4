"""The torch-free runtime: the K-step chain over pluggable step networks (see chain.py)."""
