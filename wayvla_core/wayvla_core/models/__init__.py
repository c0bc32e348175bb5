"""Models: SigLIP-style vision tower, Gemma-style decoder, planner (Token-AR / Block-AR), action expert."""
