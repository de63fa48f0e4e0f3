/* The CAN wire: SocketCAN raw frames laid out by protocols/hil.dbc (wire_can.c). */
#ifndef WIRE_CAN_H
#define WIRE_CAN_H

#include <stddef.h>

#include "node.h"

int wire_can_open(node *n, const char *interface, const char *channel, char *why, size_t why_len);

#endif
