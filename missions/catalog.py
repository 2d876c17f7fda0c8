"""The names of the appendix-A paths (``missions.paths``) and where the shipped missions are: cheap to
import."""

from pathlib import Path

PATH_NAMES = ("acrobatic-turn", "ascending-turn", "landing", "take-off")
DEFAULT_PATH = "ascending-turn"
FILES_DIR = Path(__file__).resolve().parent / "files"  # the shipped missions (package data)
