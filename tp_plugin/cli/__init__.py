"""Command-line interface (`tp`)."""
