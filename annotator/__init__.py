"""LiDAR semantic annotation: scans and datasets, projection, the Session core, the app and CLI."""

__version__ = "0.1.0"
