"""The seed's studies as functions returning data and writing tables and figures."""
