"""`linea benchmark`: Linea and its peers side by side, on the same input, in the same run."""
