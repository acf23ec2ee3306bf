"""Loop closure: place recognition, submap registration, the loop closer."""
