"""The training and evaluation recipes; installed as the package unipr3d_jax.configs (see unipr3d_jax/config_files.py)."""
