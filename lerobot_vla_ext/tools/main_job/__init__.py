"""`lerobot-vla-main`: GF-VLA, SWOL and MVP trained and evaluated against their bases (docs/main_job.md)."""
