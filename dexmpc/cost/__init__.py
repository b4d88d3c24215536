"""Cost terms (the paper's Table II), norms and weights."""
