/*
 * edgedrive's profiling qemu TCG plugin: which translation blocks a marked region executes, how often,
 * and their raw instruction bytes, so that the host can price each hot block with a CPU model
 * (llvm-mca, Cortex-A72) and weight it by its executions (src/edgedrive/pi/pi4_calibration.py).
 *
 * A calibration tool, not a counter for every run: an execution callback on every block (a call per
 * block executed, checking one flag) is far slower than insn_plugin.c's inline add, which is fine here.
 *
 * Plugin API version 1 (qemu 7.2, Debian bookworm's dynamic qemu-user); Debian ships no qemu-plugin.h,
 * so the declarations used are in qemu_plugin_v1.h (shared with insn_plugin.c).
 *
 * Markers: as insn_plugin.c, lseek(-1, EDGEDRIVE_MARK | (tag << 1) | end, SEEK_SET). Only region `tag`
 * is profiled; markers of other tags are ignored. A block is counted when it starts executing while the
 * region is open: the same rule as insn_plugin.c's inline counter, so the sum of n_insns * count equals
 * insn_plugin.c's counts of that region summed over its closings.
 *
 * Arguments: out=PATH and tag=N (both required). At exit, PATH holds
 *   "region TAG CLOSINGS INSNS"               how often the region closed; instructions inside it
 *   "block VADDR N_INSNS COUNT HEXBYTES"      one per translation executed inside the region
 *   "error MESSAGE"                           if the markers were inconsistent
 * A block translated more than once (qemu may flush and retranslate) appears once per translation.
 */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "qemu_plugin_v1.h"

EXPORT int qemu_plugin_version = 1;

#define MAX_TAGS 256

struct block {
    uint64_t vaddr;
    uint64_t n_insns;
    uint64_t count;  /* executions that started while the region was open */
    size_t n_bytes;
    unsigned char *bytes;
    struct block *next;
};

static struct block *blocks; /* every translation, newest first */
static bool region_open;
static uint64_t profiled_tag;
static uint64_t closings;
static char *out_path;
static const char *error;

static void on_exec(unsigned int vcpu, void *userdata)
{
    (void)vcpu;
    if (region_open) {
        ((struct block *)userdata)->count++;
    }
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    (void)id;
    size_t n = qemu_plugin_tb_n_insns(tb);
    size_t n_bytes = 0;
    for (size_t i = 0; i < n; i++) {
        n_bytes += qemu_plugin_insn_size(qemu_plugin_tb_get_insn(tb, i));
    }
    struct block *b = calloc(1, sizeof *b);
    unsigned char *bytes = malloc(n_bytes ? n_bytes : 1);
    if (!b || !bytes) {
        free(b);
        free(bytes);
        error = "out of memory";
        return;
    }
    size_t at = 0;
    for (size_t i = 0; i < n; i++) {
        const struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        size_t size = qemu_plugin_insn_size(insn);
        memcpy(bytes + at, qemu_plugin_insn_data(insn), size);
        at += size;
    }
    *b = (struct block){qemu_plugin_tb_vaddr(tb), n, 0, n_bytes, bytes, blocks};
    blocks = b;
    qemu_plugin_register_vcpu_tb_exec_cb(tb, on_exec, QEMU_PLUGIN_CB_NO_REGS, b);
}

static void on_syscall(qemu_plugin_id_t id, unsigned int vcpu, int64_t num, uint64_t a1, uint64_t a2,
                       uint64_t a3, uint64_t a4, uint64_t a5, uint64_t a6, uint64_t a7, uint64_t a8)
{
    (void)id; (void)vcpu; (void)a3; (void)a4; (void)a5; (void)a6; (void)a7; (void)a8;
    if (num != AARCH64_LSEEK || a1 != UINT64_MAX || (a2 & MARK_MASK) != EDGEDRIVE_MARK) {
        return;
    }
    uint64_t tag = (a2 & ~MARK_MASK) >> 1;
    bool end = a2 & 1;
    if (tag >= MAX_TAGS) {
        error = "marker tag out of range";
        return;
    }
    if (tag != profiled_tag) {
        return;
    }
    if (!end) {
        if (region_open) {
            error = "the region was opened twice without closing";
        }
        region_open = true;
        return;
    }
    if (!region_open) {
        error = "a region was closed that was never opened";
        return;
    }
    region_open = false;
    closings++;
}

static void on_atexit(qemu_plugin_id_t id, void *userdata)
{
    (void)id; (void)userdata;
    FILE *out = fopen(out_path, "w");
    if (!out) {
        fprintf(stderr, "insn_profile: cannot write %s\n", out_path);
        return;
    }
    if (error) {
        fprintf(out, "error %s\n", error);
    }
    uint64_t insns = 0;
    for (const struct block *b = blocks; b; b = b->next) {
        insns += b->n_insns * b->count;
    }
    fprintf(out, "region %llu %llu %llu\n", (unsigned long long)profiled_tag, (unsigned long long)closings,
            (unsigned long long)insns);
    for (const struct block *b = blocks; b; b = b->next) {
        if (!b->count) {
            continue;
        }
        fprintf(out, "block %llx %llu %llu ", (unsigned long long)b->vaddr, (unsigned long long)b->n_insns,
                (unsigned long long)b->count);
        for (size_t i = 0; i < b->n_bytes; i++) {
            fprintf(out, "%02x", b->bytes[i]);
        }
        fputc('\n', out);
    }
    fclose(out);
}

EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info, int argc, char **argv)
{
    bool have_tag = false;
    if (info->system_emulation) {
        fprintf(stderr, "insn_profile: for qemu-user only\n");
        return 1;
    }
    for (int i = 0; i < argc; i++) {
        if (strncmp(argv[i], "out=", 4) == 0) {
            out_path = strdup(argv[i] + 4);
        } else if (strncmp(argv[i], "tag=", 4) == 0) {
            char *end;
            profiled_tag = strtoull(argv[i] + 4, &end, 10);
            if (end == argv[i] + 4 || *end || profiled_tag >= MAX_TAGS) {
                fprintf(stderr, "insn_profile: tag must be an integer in [0, %d), got %s\n", MAX_TAGS, argv[i] + 4);
                return 1;
            }
            have_tag = true;
        } else {
            fprintf(stderr, "insn_profile: unknown argument %s\n", argv[i]);
            return 1;
        }
    }
    if (!out_path || !*out_path || !have_tag) {
        fprintf(stderr, "insn_profile: out=PATH and tag=N are required\n");
        return 1;
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_vcpu_syscall_cb(id, on_syscall);
    qemu_plugin_register_atexit_cb(id, on_atexit, NULL);
    return 0;
}
