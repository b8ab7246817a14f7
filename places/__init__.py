"""Place stage: density-clustered classes over topic mixtures (HDBSCAN, or the paper's DBSCAN) and key-place selection."""

from keyplaces.places.config import PlacesConfig
from keyplaces.places.discovery import (
    PlaceDiscovery,
    contiguous_classes,
    make_place_discovery,
)
from keyplaces.places.keyplace import KeyPlace
from keyplaces.places.stream import discover_over_stream

__all__ = ["KeyPlace", "PlaceDiscovery", "PlacesConfig", "contiguous_classes",
           "discover_over_stream", "make_place_discovery"]
