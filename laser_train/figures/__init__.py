"""Paper figures reproduced by one command each (`laser-train figure NAME`)."""
