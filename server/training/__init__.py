"""Training code: Train-only, evaluation, ConDo update rounds, replay. Never imports the web layer."""
