"""Stage I, the coarse pose estimator: dual cues (`cues`), eqs. 4–6 (`losses`), the network and its
jitted functions (`model`), training (`train`), evaluation (`evaluate`) and the training-free
geometric baseline (`homography`)."""
