"""The RGBXYZ dataset format on disk: writer, reader, labels, subsets and splits."""
