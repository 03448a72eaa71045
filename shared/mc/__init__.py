"""Monte Carlo certification: job specs, envelopes, units of work, verdicts, certificates."""
