/* MAVLink 2 signing with the MAVLink C library's own code: the key as the rig reads it
 * (protocols/mavlink_signing.py: 64 hex digits, else sha256 of a passphrase; a file must be
 * mode 600), outgoing packets signed, unsigned and wrongly signed ones refused. */
#ifndef SIGNING_H
#define SIGNING_H

#include <stddef.h>
#include <stdint.h>

#include "common/mavlink.h"

/* The key from key_file, else from $HIL_MAVLINK_KEY; 1 found, 0 none, -1 with why. */
int signing_key(const char *key_file, uint8_t key[32], char *why, size_t why_len);
/* Sign what goes out on the tx channel, verify what arrives on each rx channel (their statuses
 * from the caller's mavlink_get_channel_status: the library keeps one set per file). */
void signing_start(const uint8_t key[32], mavlink_status_t *tx, mavlink_status_t *const *rx, int n_rx);

#endif
