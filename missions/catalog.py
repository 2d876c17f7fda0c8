"""The names of the appendix-A paths (``missions.paths``), cheap to import."""

PATH_NAMES = ("acrobatic-turn", "ascending-turn", "landing", "take-off")
DEFAULT_PATH = "ascending-turn"
