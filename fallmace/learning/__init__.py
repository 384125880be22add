"""Layer 3: the MACE network and its training (Algorithm 1 of Kumar, Ha & Liu 2017), checkpoints, the export."""
