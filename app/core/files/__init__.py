"""Files at the boundary: reading text, CSV and JSON inputs with one clear message per failure, device ids, and the one writer of every output."""
