"""In-process mission simulator (valun simulate)."""
