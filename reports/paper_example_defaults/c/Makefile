# Builds the demo and a static and a shared library of ccm_control.
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall

all: example libccm_controller.a

example: example_main.c ccm_controller.c ccm_controller.h
	$(CC) $(CFLAGS) -o $@ example_main.c ccm_controller.c -lm

ccm_controller.o: ccm_controller.c ccm_controller.h
	$(CC) $(CFLAGS) -c -o $@ ccm_controller.c

libccm_controller.a: ccm_controller.o
	ar rcs $@ ccm_controller.o

libccm_controller.so: ccm_controller.c ccm_controller.h
	$(CC) $(CFLAGS) -fPIC -shared -o $@ ccm_controller.c -lm

clean:
	rm -f example ccm_controller.o libccm_controller.a libccm_controller.so

.PHONY: all clean
