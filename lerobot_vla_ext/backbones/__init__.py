"""Backbone plumbing: pi0 / pi0.5 at configurable sizes (`pi_sizes`), tokenizers without the hub
(`tokenizers`), prefix passes through the VLM by layer (`vlm_layers`) and MVP's encoders (`mvp_encoders`)."""
