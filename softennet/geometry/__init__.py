"""Camera models (pinhole, double sphere), rigid poses and view synthesis (torch)."""
