"""Dataset readers and writers: the only modules of gsat that touch dataset files on disk."""
