"""Joint training of the Cas6D networks on synthetic renders (design §6)."""
