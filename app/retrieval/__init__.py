"""Coarse retrieval: panoramas by sliding-window global descriptors, prior and covisibility (Retriever)."""

from app.retrieval.query import QueryImage, preprocess_query
from app.retrieval.retriever import RetrievalResult, Retriever
from app.retrieval.windows import WindowGeometry, crop_window, window_columns

__all__ = [
    "QueryImage",
    "RetrievalResult",
    "Retriever",
    "WindowGeometry",
    "crop_window",
    "preprocess_query",
    "window_columns",
]
