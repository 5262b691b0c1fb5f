"""Stand-in for tinympc's compiled extension (imported by the bench's install check)."""
