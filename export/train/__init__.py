"""Training loops: the base model (`amr train base`) and, later, the AMR step models."""
