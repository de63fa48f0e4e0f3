/* MAVLink 2 signing (see signing.h). */
#define _POSIX_C_SOURCE 200809L

#include "signing.h"

#include <ctype.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#define MAVLINK_EPOCH_S 1420070400ULL /* 2015-01-01T00:00:00Z */

static mavlink_signing_t tx_signing, rx_signing[4];
static mavlink_signing_streams_t streams; /* one record of stream timestamps for every channel */

static void sha256(const char *text, uint8_t out[32]) {
    mavlink_sha256_ctx ctx;
    uint8_t first[6];
    mavlink_sha256_init(&ctx);
    mavlink_sha256_update(&ctx, text, (uint32_t)strlen(text));
    mavlink_sha256_final_48(&ctx, first); /* the library keeps the whole digest in its state words */
    for (int i = 0; i < 8; i++)
        for (int b = 0; b < 4; b++)
            out[4 * i + b] = (uint8_t)(ctx.counter[i] >> (24 - 8 * b));
}

static int key_from_text(char *text, uint8_t key[32], char *why, size_t why_len) {
    while (*text && isspace((unsigned char)*text))
        text++;
    size_t n = strlen(text);
    while (n > 0 && isspace((unsigned char)text[n - 1]))
        text[--n] = '\0';
    if (n == 0) {
        snprintf(why, why_len, "signing key is empty");
        return -1;
    }
    int hex = n == 64;
    for (size_t i = 0; hex && i < n; i++)
        hex = isxdigit((unsigned char)text[i]) != 0;
    if (!hex) {
        sha256(text, key);
        return 1;
    }
    for (int i = 0; i < 32; i++) {
        char byte[3] = {text[2 * i], text[2 * i + 1], 0};
        key[i] = (uint8_t)strtoul(byte, NULL, 16);
    }
    return 1;
}

int signing_key(const char *key_file, uint8_t key[32], char *why, size_t why_len) {
    char text[1024];
    if (key_file != NULL) {
        struct stat st;
        FILE *fh = fopen(key_file, "r");
        if (fh == NULL || stat(key_file, &st) != 0) {
            snprintf(why, why_len, "cannot read signing key file %s", key_file);
            if (fh != NULL)
                fclose(fh);
            return -1;
        }
        size_t got = fread(text, 1, sizeof text - 1, fh);
        fclose(fh);
        text[got] = '\0';
        if (st.st_mode & (S_IRWXG | S_IRWXO)) {
            snprintf(why, why_len, "signing key file %s is accessible by group/others; chmod 600 it", key_file);
            return -1;
        }
        return key_from_text(text, key, why, why_len);
    }
    const char *env = getenv("HIL_MAVLINK_KEY");
    if (env == NULL)
        return 0;
    snprintf(text, sizeof text, "%s", env);
    return key_from_text(text, key, why, why_len);
}

static uint64_t timestamp_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return ((uint64_t)ts.tv_sec - MAVLINK_EPOCH_S) * 100000ULL + (uint64_t)ts.tv_nsec / 10000ULL;
}

void signing_start(const uint8_t key[32], mavlink_status_t *tx, mavlink_status_t *const *rx, int n_rx) {
    uint64_t now = timestamp_now();
    memcpy(tx_signing.secret_key, key, 32);
    tx_signing.flags = MAVLINK_SIGNING_FLAG_SIGN_OUTGOING;
    tx_signing.timestamp = now;
    tx->signing = &tx_signing;
    for (int i = 0; i < n_rx && i < 4; i++) {
        memcpy(rx_signing[i].secret_key, key, 32);
        rx_signing[i].timestamp = now; /* a new stream must be at most a minute old */
        rx_signing[i].accept_unsigned_callback = NULL; /* unsigned: refused */
        rx[i]->signing = &rx_signing[i];
        rx[i]->signing_streams = &streams;
    }
}
