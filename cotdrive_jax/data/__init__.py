"""Scenes -> tracks -> windows -> TFDS/grain batches (see docs/design.md sections 1-3)."""
