/* VK_LAYER_DEFORMNET_hide_semaphore_fd: a Vulkan layer that hides VK_KHR_external_semaphore_fd.
 *
 * SAPIEN 2.2.2's renderer (svulkan2) asks vkCreateDevice for VK_KHR_external_semaphore_fd (for CUDA
 * interop) whether or not the device lists it. Mesa's CPU driver (lavapipe, Mesa 25.0.7 from
 * bookworm-backports) does not serve it, so vkCreateDevice fails with VK_ERROR_EXTENSION_NOT_PRESENT
 * ("vk::PhysicalDevice::createDeviceUnique: ErrorExtensionNotPresent") and SAPIEN cannot render on a
 * GPU-less machine. This layer removes VK_KHR_external_semaphore_fd from the extensions a vkCreateDevice
 * call enables and passes every other call through untouched (SAPIEN uses the semaphore fd only to hand
 * frames to CUDA, which the CPU path never does). Enable it with
 *   VK_LAYER_PATH=<folder of VkLayer_DEFORMNET_hide_semaphore_fd.json>
 *   VK_INSTANCE_LAYERS=VK_LAYER_DEFORMNET_hide_semaphore_fd
 * (deformnet_envs.backends.maniskill2 sets both on its CPU path). Set VK_HIDE_SEMAPHORE_FD_DEBUG=1 to
 * print what it removed. Built by scripts/maniskill2_venv.sh:
 *   gcc -shared -fPIC -O2 -o libVkLayer_DEFORMNET_hide_semaphore_fd.so vk_hide_semaphore_fd.c
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <vulkan/vulkan.h>
#include <vulkan/vk_layer.h>

#define LAYER_NAME "VK_LAYER_DEFORMNET_hide_semaphore_fd"
#define HIDDEN VK_KHR_EXTERNAL_SEMAPHORE_FD_EXTENSION_NAME
#define EXPORT __attribute__((visibility("default")))

static PFN_vkGetInstanceProcAddr next_gipa = NULL;
static PFN_vkGetDeviceProcAddr next_gdpa = NULL;
static VkInstance last_instance = VK_NULL_HANDLE;

static int debug(void) {
  const char *v = getenv("VK_HIDE_SEMAPHORE_FD_DEBUG");
  return v && *v && strcmp(v, "0") != 0;
}

static VkResult VKAPI_CALL layer_CreateInstance(const VkInstanceCreateInfo *info, const VkAllocationCallbacks *alloc,
                                                VkInstance *instance) {
  VkLayerInstanceCreateInfo *link = (VkLayerInstanceCreateInfo *)info->pNext;
  while (link && !(link->sType == VK_STRUCTURE_TYPE_LOADER_INSTANCE_CREATE_INFO && link->function == VK_LAYER_LINK_INFO))
    link = (VkLayerInstanceCreateInfo *)link->pNext;
  if (!link) return VK_ERROR_INITIALIZATION_FAILED;
  PFN_vkGetInstanceProcAddr gipa = link->u.pLayerInfo->pfnNextGetInstanceProcAddr;
  link->u.pLayerInfo = link->u.pLayerInfo->pNext;
  PFN_vkCreateInstance create = (PFN_vkCreateInstance)gipa(VK_NULL_HANDLE, "vkCreateInstance");
  if (!create) return VK_ERROR_INITIALIZATION_FAILED;
  VkResult r = create(info, alloc, instance);
  if (r == VK_SUCCESS) {
    next_gipa = gipa;
    last_instance = *instance;
  }
  return r;
}

static VkResult VKAPI_CALL layer_CreateDevice(VkPhysicalDevice gpu, const VkDeviceCreateInfo *info,
                                              const VkAllocationCallbacks *alloc, VkDevice *device) {
  VkLayerDeviceCreateInfo *link = (VkLayerDeviceCreateInfo *)info->pNext;
  while (link && !(link->sType == VK_STRUCTURE_TYPE_LOADER_DEVICE_CREATE_INFO && link->function == VK_LAYER_LINK_INFO))
    link = (VkLayerDeviceCreateInfo *)link->pNext;
  if (!link) return VK_ERROR_INITIALIZATION_FAILED;
  PFN_vkGetInstanceProcAddr gipa = link->u.pLayerInfo->pfnNextGetInstanceProcAddr;
  PFN_vkGetDeviceProcAddr gdpa = link->u.pLayerInfo->pfnNextGetDeviceProcAddr;
  link->u.pLayerInfo = link->u.pLayerInfo->pNext;
  PFN_vkCreateDevice create = (PFN_vkCreateDevice)gipa(last_instance, "vkCreateDevice");
  if (!create) return VK_ERROR_INITIALIZATION_FAILED;

  const char **names = calloc(info->enabledExtensionCount + 1, sizeof(char *));
  if (!names) return VK_ERROR_OUT_OF_HOST_MEMORY;
  uint32_t kept = 0;
  for (uint32_t i = 0; i < info->enabledExtensionCount; ++i) {
    if (debug()) fprintf(stderr, "[" LAYER_NAME "] vkCreateDevice asks for %s\n", info->ppEnabledExtensionNames[i]);
    if (strcmp(info->ppEnabledExtensionNames[i], HIDDEN) == 0) {
      if (debug()) fprintf(stderr, "[" LAYER_NAME "] vkCreateDevice: dropped %s\n", HIDDEN);
      continue;
    }
    names[kept++] = info->ppEnabledExtensionNames[i];
  }
  VkDeviceCreateInfo copy = *info;
  copy.enabledExtensionCount = kept;
  copy.ppEnabledExtensionNames = names;
  VkResult r = create(gpu, &copy, alloc, device);
  free(names);
  if (r == VK_SUCCESS) next_gdpa = gdpa;
  return r;
}


/* The loader checks vkCreateDevice's extension list against the driver's and the active layers' before any
 * layer runs, so the manifest declares VK_KHR_external_semaphore_fd as this layer's device extension (the
 * request then reaches layer_CreateDevice, which drops it). Its two entry points fail loudly: nothing on
 * the CPU path exports or imports a semaphore fd. */
static VkResult VKAPI_CALL layer_GetSemaphoreFdKHR(VkDevice device, const VkSemaphoreGetFdInfoKHR *info, int *fd) {
  (void)device; (void)info; (void)fd;
  fprintf(stderr, "[" LAYER_NAME "] vkGetSemaphoreFdKHR called: not available (the driver has no " HIDDEN ")\n");
  return VK_ERROR_FEATURE_NOT_PRESENT;
}

static VkResult VKAPI_CALL layer_ImportSemaphoreFdKHR(VkDevice device, const VkImportSemaphoreFdInfoKHR *info) {
  (void)device; (void)info;
  fprintf(stderr, "[" LAYER_NAME "] vkImportSemaphoreFdKHR called: not available (the driver has no " HIDDEN ")\n");
  return VK_ERROR_FEATURE_NOT_PRESENT;
}

EXPORT VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL vkGetDeviceProcAddr(VkDevice device, const char *name);

EXPORT VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL vkGetInstanceProcAddr(VkInstance instance, const char *name) {
  if (strcmp(name, "vkGetInstanceProcAddr") == 0) return (PFN_vkVoidFunction)vkGetInstanceProcAddr;
  if (strcmp(name, "vkGetDeviceProcAddr") == 0) return (PFN_vkVoidFunction)vkGetDeviceProcAddr;
  if (strcmp(name, "vkCreateInstance") == 0) return (PFN_vkVoidFunction)layer_CreateInstance;
  if (strcmp(name, "vkCreateDevice") == 0) return (PFN_vkVoidFunction)layer_CreateDevice;
  return next_gipa ? next_gipa(instance, name) : NULL;
}

EXPORT VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL vkGetDeviceProcAddr(VkDevice device, const char *name) {
  if (strcmp(name, "vkGetDeviceProcAddr") == 0) return (PFN_vkVoidFunction)vkGetDeviceProcAddr;
  if (strcmp(name, "vkGetSemaphoreFdKHR") == 0) return (PFN_vkVoidFunction)layer_GetSemaphoreFdKHR;
  if (strcmp(name, "vkImportSemaphoreFdKHR") == 0) return (PFN_vkVoidFunction)layer_ImportSemaphoreFdKHR;
  return next_gdpa ? next_gdpa(device, name) : NULL;
}

EXPORT VKAPI_ATTR VkResult VKAPI_CALL vkNegotiateLoaderLayerInterfaceVersion(VkNegotiateLayerInterface *s) {
  if (s->loaderLayerInterfaceVersion > 2) s->loaderLayerInterfaceVersion = 2;
  s->pfnGetInstanceProcAddr = vkGetInstanceProcAddr;
  s->pfnGetDeviceProcAddr = vkGetDeviceProcAddr;
  s->pfnGetPhysicalDeviceProcAddr = NULL;
  return VK_SUCCESS;
}
