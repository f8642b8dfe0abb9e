"""What every procedure shares: closed-loop evaluation on one pool of processes (evaluate), the
one table renderer and the one doc patcher (tables), the thesis's figures (figures), how a chosen
model is shipped (shipping). Nothing here imports a chapter or a study."""

# Where runs write by default. A --quick run never writes over the full one's files: its
# calibration, and (lfd, adapt) its docs and models, live apart.
QUICK_DIR = "recordings/quick"
