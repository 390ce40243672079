"""pgsim: run the falsification checklist for simulator-RL safety claims."""

from pgsim.arithmetic import pin_kernels

pin_kernels()  # before numpy or torch load their kernels: see pgsim/arithmetic.py

__version__ = "0.1.0"
