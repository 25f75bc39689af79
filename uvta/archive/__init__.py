"""The episode archive: message schemas, topics, the writer, repair and the one reader."""
