"""The MCAP format: reader, writer, record layouts, decoding, Foxglove message builders."""
