"""Stage II, diffusion refinement: the noise schedule and DDIM (`diffusion`), and the pose-conditioned
world model that imagines the view after a candidate action (`model`)."""
