"""pgsim: run the falsification checklist for simulator-RL safety claims."""
__version__ = "0.1.0"
