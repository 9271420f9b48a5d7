"""Place-recognition datasets in their real on-disk formats, read into one small record type."""

from unipr3d_jax.data.records import DatasetError, PlaceSet

__all__ = ["DatasetError", "PlaceSet"]
