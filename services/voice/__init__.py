"""Voice: speech to operator prompts."""
