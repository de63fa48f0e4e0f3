/* The MAVLink 2 wire: udpout to the plant, binding, packet sequence, signing (wire_mavlink.c). */
#ifndef WIRE_MAVLINK_H
#define WIRE_MAVLINK_H

#include <stddef.h>

#include "node.h"

/* Sign when a key is found (key_file, else $HIL_MAVLINK_KEY) unless no_signing; 0, or -1 with why. */
int wire_mavlink_open(node *n, const char *url, int no_signing, const char *key_file, char *why, size_t why_len);

#endif
