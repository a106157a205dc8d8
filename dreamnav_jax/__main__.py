import sys

from dreamnav_jax.cli import main

sys.exit(main())
