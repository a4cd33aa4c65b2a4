"""Pair-set evaluation: a registry of registration methods and the `amr eval` harness."""
