/* heat1d.c: soc's built-in heat1d slab as an external simulator speaking soc's stdin/stdout
 * protocol (docs/models.md "The protocol (version 1)"; version 2 with disturbance_channels > 0:
 * READY declares "protocol": 2 and n_w, and every STEP brings W (B, n_w) between U and X).
 * C99, libc and libm only.
 *
 *   dT/dt = K(x, T) d2T/dx2 - eta T + sum_i b_i(x) u_i + sum_i g_i(x) w_i     on [0, L]
 *   dT/dx = 0 at x = 0 (ghost node), T(L) = T_right (not a state), unknowns at x_i = i L / n.
 *   Backward Euler with K lagged at the old temperature; each rollout's tridiagonal system is
 *   built and eliminated in one forward pass (Thomas), then back-substituted.
 *
 * The arithmetic is soc_cli/models/heat1d.py's numba kernel (_sweep_rows), operation for
 * operation, so the two agree to rounding (the heater profile's exp() is libm's here and
 * numpy's there). Build with -ffp-contract=off: a fused multiply-add would change the rounding.
 *
 * Protocol summary: every frame is a 16-byte header {char magic[4] = "SOCP"; uint32 type, a, b}
 * (little-endian) and a payload. soc sends HELLO (params as JSON), we answer READY (metadata as
 * JSON, then x0 and coords as float64); then STEP (B rows of u, then B rows of x) -> STATE,
 * OBSERVE (B rows of x) -> OUTPUT, until BYE or end of input. Failures: an ERROR frame.
 */
#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

enum { HELLO = 1, READY = 2, STEP = 3, STATE = 4, OBSERVE = 5, OUTPUT = 6, BYE = 7, ERROR = 9 };

/* ---- frames ---------------------------------------------------------------------------- */

static uint32_t get_u32(const unsigned char *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static void put_u32(unsigned char *p, uint32_t v) {
    p[0] = (unsigned char)v; p[1] = (unsigned char)(v >> 8);
    p[2] = (unsigned char)(v >> 16); p[3] = (unsigned char)(v >> 24);
}

/* Read a header; 0 at a clean end of input (soc went away: exit quietly). */
static int read_header(uint32_t *type, uint32_t *a, uint32_t *b) {
    unsigned char h[16];
    size_t got = fread(h, 1, 16, stdin);
    if (got == 0) return 0;
    if (got != 16 || memcmp(h, "SOCP", 4) != 0) {
        fprintf(stderr, "heat1d: not a protocol frame on stdin\n");
        exit(2);
    }
    *type = get_u32(h + 4); *a = get_u32(h + 8); *b = get_u32(h + 12);
    return 1;
}

static void read_exact(void *buf, size_t n) {
    if (n && fread(buf, 1, n, stdin) != n) {
        fprintf(stderr, "heat1d: input ended inside a frame\n");
        exit(2);
    }
}

static void write_header(uint32_t type, uint32_t a, uint32_t b) {
    unsigned char h[16];
    memcpy(h, "SOCP", 4);
    put_u32(h + 4, type); put_u32(h + 8, a); put_u32(h + 12, b);
    fwrite(h, 1, 16, stdout);
}

/* The doubles are sent as they are in memory: this assumes a little-endian machine (x86, ARM). */
static void write_doubles(const double *x, size_t n) { fwrite(x, sizeof(double), n, stdout); }

static void fail(const char *message) {
    write_header(ERROR, (uint32_t)strlen(message), 0);
    fwrite(message, 1, strlen(message), stdout);
    fflush(stdout);
    exit(1);
}

static void *xmalloc(size_t n) {
    void *p = malloc(n ? n : 1);
    if (!p) fail("heat1d: out of memory");
    return p;
}

/* ---- the params: a flat JSON object of numbers and lists of numbers ---------------------- */

#define MAX_NODES 4096
typedef struct {
    long n;
    double length, dt, T_initial, T_right, K0, K_x, K_T, T_ref, T_scale, K_floor, eta, sigma, peak;
    double n_w, w_sigma, w_peak; /* disturbance_channels (an integer), _sigma, _peak */
    long heaters[MAX_NODES], sensors[MAX_NODES];
    int n_heaters, n_sensors; /* -1: the default */
} Params;

static const char *skip(const char *p) { while (isspace((unsigned char)*p)) p++; return p; }

static const char *number(const char *p, double *out, char *err) {
    char *end;
    *out = strtod(p, &end);
    if (end == p) { strcpy(err, "expected a number"); return NULL; }
    return end;
}

static const char *int_list(const char *p, long *out, int *count, char *err) {
    *count = 0;
    p = skip(p + 1);
    if (*p == ']') return p + 1;
    for (;;) {
        double v;
        if (!(p = number(skip(p), &v, err))) return NULL;
        if (v != floor(v) || *count >= MAX_NODES) { strcpy(err, "expected a list of grid indices"); return NULL; }
        out[(*count)++] = (long)v;
        p = skip(p);
        if (*p == ']') return p + 1;
        if (*p != ',') { strcpy(err, "expected ',' or ']' in a list"); return NULL; }
        p++;
    }
}

static void parse_params(const char *json, Params *P) {
    static char err[256], msg[512];
    struct { const char *key; double *value; } scalars[] = {
        {"length", &P->length}, {"dt", &P->dt}, {"T_initial", &P->T_initial}, {"T_right", &P->T_right},
        {"K0", &P->K0}, {"K_x", &P->K_x}, {"K_T", &P->K_T}, {"T_ref", &P->T_ref}, {"T_scale", &P->T_scale},
        {"K_floor", &P->K_floor}, {"eta", &P->eta}, {"heater_sigma", &P->sigma}, {"heater_peak", &P->peak},
        {"disturbance_channels", &P->n_w}, {"disturbance_sigma", &P->w_sigma}, {"disturbance_peak", &P->w_peak},
    };
    const int n_scalars = (int)(sizeof scalars / sizeof scalars[0]);
    const char *p = skip(json);
    err[0] = 0;
    if (*p++ != '{') fail("heat1d: params must be a JSON object");
    p = skip(p);
    if (*p == '}') return;
    for (;;) {
        char key[64];
        size_t len = 0;
        double v;
        int i;
        p = skip(p);
        if (*p++ != '"') fail("heat1d: params: expected a key");
        while (*p && *p != '"' && len < sizeof key - 1) key[len++] = *p++;
        key[len] = 0;
        if (*p++ != '"') fail("heat1d: params: key too long");
        p = skip(p);
        if (*p++ != ':') fail("heat1d: params: expected ':'");
        p = skip(p);
        if (strcmp(key, "heater_nodes") == 0 || strcmp(key, "sensor_nodes") == 0) {
            int heaters = key[0] == 'h';
            if (*p != '[') { snprintf(msg, sizeof msg, "model.params.%s: expected a list of grid indices", key); fail(msg); }
            p = int_list(p, heaters ? P->heaters : P->sensors, heaters ? &P->n_heaters : &P->n_sensors, err);
            if (!p) { snprintf(msg, sizeof msg, "model.params.%s: %s", key, err); fail(msg); }
        } else {
            for (i = 0; i < n_scalars && strcmp(key, scalars[i].key) != 0; i++) {}
            if (i == n_scalars && strcmp(key, "n") != 0) {
                snprintf(msg, sizeof msg, "model.params: heat1d_c does not accept '%s' (it accepts n, length, dt, "
                         "T_initial, T_right, K0, K_x, K_T, T_ref, T_scale, K_floor, eta, heater_nodes, heater_sigma, "
                         "heater_peak, sensor_nodes, disturbance_channels, disturbance_sigma, disturbance_peak)", key);
                fail(msg);
            }
            if (!(p = number(p, &v, err)) || !isfinite(v)) {
                snprintf(msg, sizeof msg, "model.params.%s: expected a finite number", key);
                fail(msg);
            }
            if (i == n_scalars) {
                if (v != floor(v) || v < 3 || v > 1e9) fail("model.params.n: must be an integer >= 3");
                P->n = (long)v;
            } else {
                *scalars[i].value = v;
            }
        }
        p = skip(p);
        if (*p == '}') return;
        if (*p++ != ',') fail("heat1d: params: expected ',' or '}'");
    }
}

/* ---- the model --------------------------------------------------------------------------- */

typedef struct {
    long n, n_u, n_y, n_w; /* n_w: 0 = no disturbance channels (protocol version 1) */
    double dx, c_r, c_diag, K_floor, K_T, T_ref, T_scale, dt, T_right;
    double *coords, *K_space, *heater; /* heater: (n, n_u + n_w) row-major: heaters, then disturbances */
    long *heaters, *sensors;
} Model;

static void check_nodes(const char *name, const long *nodes, int count, long n) {
    static char msg[256];
    int i;
    if (count == 0) { snprintf(msg, sizeof msg, "model.params.%s: expected a non-empty list of grid indices", name); fail(msg); }
    for (i = 0; i < count; i++)
        if (nodes[i] < 0 || nodes[i] >= n) {
            snprintf(msg, sizeof msg, "model.params.%s: indices must be in 0..%ld, got %ld", name, n - 1, nodes[i]);
            fail(msg);
        }
}

static void build(const Params *P, Model *M) {
    static const double fractions[5] = {0.1, 0.3, 0.5, 0.7, 0.9};
    long i, j, n = P->n;
    if (!(P->length > 0)) fail("model.params.length: must be a finite number > 0");
    if (!(P->dt > 0)) fail("model.params.dt: must be a finite number > 0");
    if (!(P->T_scale > 0)) fail("model.params.T_scale: must be a finite number > 0");
    if (!(P->sigma > 0)) fail("model.params.heater_sigma: must be a finite number > 0");
    if (P->K0 < 0 || P->K_floor < 0 || P->eta < 0) fail("model.params: K0, K_floor and eta must be >= 0");
    if (1 + P->K_x < 0) fail("model.params.K_x: diffusivity would be negative at x = L");
    if (P->n_w != floor(P->n_w) || P->n_w < 0 || P->n_w > MAX_NODES)
        fail("model.params.disturbance_channels: expected a non-negative integer");
    if (!(P->w_sigma > 0) || !(P->w_peak > 0))
        fail("model.params: disturbance_sigma and disturbance_peak must be positive numbers");
    M->n_w = (long)P->n_w;
    M->n = n;
    M->n_u = P->n_heaters < 0 ? 5 : P->n_heaters;
    M->heaters = xmalloc((size_t)M->n_u * sizeof(long));
    for (j = 0; j < M->n_u; j++)  /* nearbyint: round half to even, as Python's round() */
        M->heaters[j] = P->n_heaters < 0 ? (long)nearbyint(fractions[j] * (double)n) : P->heaters[j];
    check_nodes("heater_nodes", M->heaters, (int)M->n_u, n);
    M->n_y = P->n_sensors < 0 ? M->n_u : P->n_sensors;
    M->sensors = xmalloc((size_t)M->n_y * sizeof(long));
    for (j = 0; j < M->n_y; j++) M->sensors[j] = P->n_sensors < 0 ? M->heaters[j] : P->sensors[j];
    check_nodes("sensor_nodes", M->sensors, (int)M->n_y, n);

    M->dx = P->length / (double)n;
    M->coords = xmalloc((size_t)n * sizeof(double));
    M->K_space = xmalloc((size_t)n * sizeof(double));
    M->heater = xmalloc((size_t)(n * (M->n_u + M->n_w)) * sizeof(double));
    for (i = 0; i < n; i++) {
        M->coords[i] = (double)i * M->dx;
        M->K_space[i] = P->K0 * (1.0 + P->K_x * M->coords[i] / P->length);
    }
    for (i = 0; i < n; i++)
        for (j = 0; j < M->n_u; j++) {
            double z = (M->coords[i] - M->coords[M->heaters[j]]) / P->sigma;
            M->heater[i * (M->n_u + M->n_w) + j] = P->peak * exp(-0.5 * (z * z));
        }
    for (i = 0; i < n; i++)  /* channel j centred at (j + 1/2) L / n_w, as the built-in's */
        for (j = 0; j < M->n_w; j++) {
            double z = (M->coords[i] - ((double)j + 0.5) * P->length / (double)M->n_w) / P->w_sigma;
            M->heater[i * (M->n_u + M->n_w) + M->n_u + j] = P->w_peak * exp(-0.5 * (z * z));
        }
    M->c_r = P->dt / pow(M->dx, 2.0);
    M->c_diag = 1.0 + P->eta * P->dt;
    M->K_floor = P->K_floor; M->K_T = P->K_T; M->T_ref = P->T_ref; M->T_scale = P->T_scale;
    M->dt = P->dt; M->T_right = P->T_right;
}

/* One backward-Euler step of one rollout: x, u (n_u + n_w: the inputs, then w) -> out; work holds 3n doubles. */
static void step_row(const Model *M, const double *x, const double *u, double *out, double *work) {
    const long n = M->n, n_u = M->n_u + M->n_w;
    double *b = work, *d = work + n, *r = work + 2 * n; /* rhs -> b' -> T_new, d', r */
    long i, j;
    for (i = 0; i < n; i++) b[i] = x[i];
    for (i = 0; i < n; i++) {
        double factor = 1.0 + M->K_T * (b[i] - M->T_ref) / M->T_scale;
        r[i] = M->c_r * (M->K_space[i] * (factor < M->K_floor ? M->K_floor : factor));
        for (j = 0; j < n_u; j++) b[i] += (M->dt * u[j]) * M->heater[i * n_u + j];
        if (i == n - 1) b[i] += r[i] * M->T_right;
        if (i == 0) {
            d[0] = M->c_diag + 2.0 * r[0];
        } else {
            double ghost = i == 1 ? 2.0 : 1.0; /* upper_0 = -2 r_0: the ghost node T_{-1} = T_1 */
            double fact = -r[i] / d[i - 1];
            d[i] = (M->c_diag + 2.0 * r[i]) - fact * -(ghost * r[i - 1]);
            b[i] = b[i] - fact * b[i - 1];
        }
    }
    b[n - 1] = b[n - 1] / d[n - 1];
    for (i = n - 2; i >= 0; i--) {
        double ghost = i == 0 ? 2.0 : 1.0;
        b[i] = (b[i] - -(ghost * r[i]) * b[i + 1]) / d[i];
    }
    for (i = 0; i < n; i++) out[i] = b[i];
}

/* ---- the handshake's JSON ----------------------------------------------------------------- */

typedef struct { char *s; size_t len, cap; } Text;

static void add(Text *t, const char *fmt, ...) {
    for (;;) {
        va_list ap;
        int k;
        va_start(ap, fmt);
        k = vsnprintf(t->s + t->len, t->cap - t->len, fmt, ap);
        va_end(ap);
        if (k >= 0 && (size_t)k < t->cap - t->len) { t->len += (size_t)k; return; }
        t->cap = 2 * t->cap + (size_t)(k > 0 ? k : 256);
        t->s = realloc(t->s, t->cap);
        if (!t->s) fail("heat1d: out of memory");
    }
}

static void ready(const Model *M, const Params *P) {
    Text t = {NULL, 0, 0};
    long i, j;
    double *values;
    t.cap = 4096;
    t.s = xmalloc(t.cap);
    t.s[0] = 0;
    add(&t, "{\"n_x\":%ld,\"n_u\":%ld,\"n_y\":%ld,\"dt\":%.17g,\"coords_dim\":1,\"coords_unit\":\"m\","
        "\"state_name\":\"temperature\",\"state_unit\":\"\xc2\xb0" "F\",\"input_name\":\"heater input\",",
        M->n, M->n_u, M->n_y, M->dt);
    if (M->n_w) add(&t, "\"protocol\":2,\"n_w\":%ld,", M->n_w);
    add(&t, "\"u_lower\":[");
    for (j = 0; j < M->n_u; j++) add(&t, "%s0.0", j ? "," : "");
    add(&t, "],\"u_upper\":[");
    for (j = 0; j < M->n_u; j++) add(&t, "%s20.0", j ? "," : "");
    add(&t, "],\"input_names\":[");
    for (j = 0; j < M->n_u; j++) add(&t, "%s\"heater@%.3fm\"", j ? "," : "", M->coords[M->heaters[j]]);
    add(&t, "],\"output_names\":[");
    for (j = 0; j < M->n_y; j++) add(&t, "%s\"T@%.3fm\"", j ? "," : "", M->coords[M->sensors[j]]);
    add(&t, "],\"default_cost\":{\"target\":150.0,\"hold_start\":37.5,\"transient_weight\":0.01,\"hold_weight\":1.0,"
        "\"control_weight\":0.01,\"covariance_weight\":0.1,\"u_lower\":0.0,\"u_upper\":20.0,\"band\":3.0}}");
    values = xmalloc((size_t)(2 * M->n) * sizeof(double));
    for (i = 0; i < M->n; i++) { values[i] = P->T_initial; values[M->n + i] = M->coords[i]; }
    write_header(READY, (uint32_t)t.len, (uint32_t)(2 * M->n));
    fwrite(t.s, 1, t.len, stdout);
    write_doubles(values, (size_t)(2 * M->n));
    fflush(stdout);
    free(values);
    free(t.s);
}

/* ---- the loop ------------------------------------------------------------------------------- */

int main(void) {
    Params P = {100, 0.6, 0.25, 100.0, 150.0, 1.5e-3, 0.5, 0.6, 100.0, 50.0, 0.2, 0.005, 0.02, 4.0,
                0.0, 0.05, 1.0, {0}, {0}, -1, -1};
    Model M;
    uint32_t type, a, b;
    char *json;
    double *x = NULL, *u = NULL, *out = NULL, *work;
    size_t rows_cap = 0;

    if (!read_header(&type, &a, &b)) return 0;
    if (type != HELLO) fail("heat1d: expected HELLO first");
    if (b != 1) fail("heat1d: speaks protocol version 1 only");
    json = xmalloc((size_t)a + 1);
    read_exact(json, a);
    json[a] = 0;
    parse_params(json, &P);
    free(json);
    build(&P, &M);
    ready(&M, &P);
    work = xmalloc((size_t)(3 * M.n) * sizeof(double));

    while (read_header(&type, &a, &b)) {
        size_t B = a, r;
        if (type == BYE) break;
        if (type != STEP && type != OBSERVE) fail("heat1d: unexpected message type");
        if (B > rows_cap) {
            free(x); free(u); free(out);
            x = xmalloc(B * (size_t)M.n * sizeof(double));
            u = xmalloc(B * (size_t)(M.n_u + M.n_w) * sizeof(double));
            out = xmalloc(B * (size_t)M.n * sizeof(double));
            rows_cap = B;
        }
        if (type == STEP) { /* U comes first, then W (version 2), then X; each row of u holds [u, w] */
            size_t m = (size_t)(M.n_u + M.n_w);
            for (r = 0; r < B; r++) read_exact(u + r * m, (size_t)M.n_u * sizeof(double));
            for (r = 0; r < B && M.n_w; r++) read_exact(u + r * m + M.n_u, (size_t)M.n_w * sizeof(double));
        }
        read_exact(x, B * (size_t)M.n * sizeof(double));
        if (type == STEP) {
            for (r = 0; r < B; r++) step_row(&M, x + r * M.n, u + r * (M.n_u + M.n_w), out + r * M.n, work);
            write_header(STATE, a, 0);
            write_doubles(out, B * (size_t)M.n);
        } else {
            long j;
            for (r = 0; r < B; r++)
                for (j = 0; j < M.n_y; j++) out[r * M.n_y + j] = x[r * M.n + M.sensors[j]];
            write_header(OUTPUT, a, 0);
            write_doubles(out, B * (size_t)M.n_y);
        }
        fflush(stdout);
    }
    return 0;
}
