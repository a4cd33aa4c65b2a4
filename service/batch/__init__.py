"""Batch registration of scan folders: the pose graph that makes them one map (`posegraph`)."""
