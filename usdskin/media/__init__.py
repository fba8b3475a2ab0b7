"""Images: OpenImageIO reading and writing, plate sequences, the skin texture, colour conversion
through OpenColorIO.
"""
