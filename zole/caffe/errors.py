"""The two errors a Caffe checkpoint can raise.

``CaffeFormatError``: the bytes are not a well-formed Caffe checkpoint (truncated, foreign file,
corrupt protobuf or HDF5). ``BlobMismatchError``: the checkpoint is well formed but its blobs do
not fit the model (missing, extra or mis-shaped blobs, all of them named in one message).
Both are ``ValueError`` subclasses so that a caller that only knows "bad input" can catch them.
"""


class CaffeFormatError(ValueError):
    """A Caffe checkpoint that cannot be decoded."""


class BlobMismatchError(ValueError):
    """Caffe blobs that do not match the model they are loaded into."""
