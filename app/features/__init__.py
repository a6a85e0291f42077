"""Local features and matchers behind one interface (see base.FeatureBackend)."""

from app.features.base import FeatureBackend, Features, ImageSize

__all__ = ["FeatureBackend", "Features", "ImageSize"]
