"""The data layer's error: an episode, a file or a declaration that breaks its contract."""


class EpisodeError(ValueError):
    """An episode that breaks the contract of data/episode.py; the message names the field (and file)."""
