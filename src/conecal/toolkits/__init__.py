"""Other tools' geometry: RTK, ASTRA, TIGRE, CIL, projection matrices, Nikon; an FDK reconstruction check."""
