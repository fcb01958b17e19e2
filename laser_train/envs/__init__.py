"""Small environments of this project's own (the paper's illustrative examples)."""
