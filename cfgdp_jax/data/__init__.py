"""Episodes on disk: MCAP writer and reader, dataset loading and caching, demo generation."""
