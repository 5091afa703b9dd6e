"""The decoder: subscribe, decode, pose the BDP body, render, and serve video over HTTP."""
