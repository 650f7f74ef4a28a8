"""Training code: Train-only, evaluation, ConDo update rounds, replay. Never imports the web layer."""

# Cap of a from-scratch training (Train-only, Re-train). Early stopping normally ends it first; 4000 was
# too few on office-loop (both models still improving, so the budget b undercounted: docs/results.md).
MAX_ITERS = 6000
