import sys

from unipr3d_jax.place_index.command import main

sys.exit(main())
