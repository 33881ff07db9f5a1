"""Applications on top of the converters and the model: the demo."""
