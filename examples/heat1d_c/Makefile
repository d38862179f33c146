# The heat1d example simulator in C (soc's stdin/stdout protocol). `make` here, or `make examples`
# at the top of the repository. -ffp-contract=off: no fused multiply-adds, so the arithmetic
# rounds as the built-in heat1d's does.
CC      ?= cc
CFLAGS  ?= -O2 -std=c99 -Wall -Wextra -pedantic
CFLAGS  += -ffp-contract=off
LDLIBS  += -lm
OUT     ?= heat1d

$(OUT): heat1d.c
	$(CC) $(CFLAGS) -o $@ heat1d.c $(LDLIBS)

clean:
	rm -f heat1d

.PHONY: clean
