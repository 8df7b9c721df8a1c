"""depth-watch serve: the shore web page (live fleet view, commands, replay)."""
