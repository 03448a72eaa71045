"""LMI stability certificates of the attitude loops (SPEC §7)."""
