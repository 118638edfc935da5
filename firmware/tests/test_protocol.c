#include "test.h"
void suite_protocol(void) {}
