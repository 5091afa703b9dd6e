"""Everything on the wire and in files: the BAP table, frames, packets, entropy coding, BDP messages."""
